"""The fused Warp sweep (dgps/lqg/fused.py) against the batched torch sweep it replaces."""
import pytest
import torch

from dgps.lqg import dualist_update, evaluate_multipliers
from dgps.lqg import fused
from tests.lqg_problems import random_problem


def _candidates(M, C, seed):
    g = torch.Generator().manual_seed(seed)
    eta = torch.exp(2 * torch.randn(M, C, generator=g, dtype=torch.float64))
    omega = 0.5 * torch.rand(M, C, generator=g, dtype=torch.float64)
    nu = 3.0 * torch.rand(M, C, generator=g, dtype=torch.float64)
    return eta, omega, nu


@pytest.mark.parametrize("seed,dX,dU", [(0, 5, 2), (1, 6, 3), (2, 4, 1)])
def test_fused_sweep_equals_torch_sweep(seed, dX, dU):
    # random multipliers: some candidates have D <= 0 or a Q_uu that is not positive definite
    # (negative nu weights the bad term's -log b negatively), so failure flags are covered too
    prob = random_problem(M=3, T=30, dX=dX, dU=dU, seed=seed)
    eta, omega, nu = _candidates(3, 16, seed)
    st_t, bp_t = evaluate_multipliers(*prob, eta=eta, omega=omega, nu=nu, backend="torch")
    st_w, bp_w = evaluate_multipliers(*prob, eta=eta, omega=omega, nu=nu, backend="warp")
    assert torch.equal(st_t["ok"], st_w["ok"])
    assert 0 < int(st_t["ok"].sum()) < st_t["ok"].numel()  # both outcomes occur
    for n in ("kl_prior", "kl_good", "kl_bad", "cost", "dual"):
        a, b = st_t[n], st_w[n]
        ok = st_t["ok"]
        assert torch.allclose(a[ok], b[ok], rtol=1e-9, atol=1e-9), n
        assert torch.isfinite(b[ok]).all() and (b[~ok] == (-float("inf") if n == "dual" else 0)).all()
    for n in ("K", "k", "cov", "logdet"):
        assert torch.allclose(getattr(bp_t, n), getattr(bp_w, n), rtol=1e-9, atol=1e-10), n
    assert torch.equal(bp_t.ok, bp_w.ok)


@pytest.mark.parametrize("with_good,with_bad", [(False, False), (True, False), (False, True)])
def test_fused_sweep_with_subsets_of_references(with_good, with_bad):
    dyn, cost, prior, good, bad = random_problem(M=2, T=20, dX=4, dU=2, seed=3)
    g, b = (good if with_good else None), (bad if with_bad else None)
    eta, omega, nu = _candidates(2, 8, 3)
    st_t, _ = evaluate_multipliers(dyn, cost, prior, g, b, eta=eta, omega=omega, nu=nu,
                                   backend="torch")
    st_w, _ = evaluate_multipliers(dyn, cost, prior, g, b, eta=eta, omega=omega, nu=nu,
                                   backend="warp")
    assert torch.equal(st_t["ok"], st_w["ok"])
    for n in ("kl_prior", "kl_good", "kl_bad", "cost"):
        assert torch.allclose(st_t[n], st_w[n], rtol=1e-9, atol=1e-9), n


@pytest.mark.parametrize("backend", ["warp", "warp_tiles"])
def test_dualist_update_same_result_on_both_backends(backend):
    # warp_tiles: the block kernel (tests/test_lqg_tiles.py)
    dyn, cost, prior, good, bad = random_problem(M=3, T=40, dX=4, dU=2, seed=5)
    kw = dict(eps=2.0, chi=15.0, xi=40.0, infeasible="cap")
    rt = dualist_update(dyn, cost, prior, good, bad, backend="torch", **kw)
    rw = dualist_update(dyn, cost, prior, good, bad, backend=backend, **kw)
    assert rt.fallback == rw.fallback and rt.n_passes == rw.n_passes
    for n in ("eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad", "expected_cost"):
        assert torch.allclose(getattr(rt, n), getattr(rw, n), rtol=1e-7, atol=1e-9), n
    assert torch.allclose(rt.policy.K, rw.policy.K, rtol=1e-7, atol=1e-9)


def test_fused_results_do_not_depend_on_cpu_threads():
    prob = random_problem(M=2, T=25, dX=4, dU=2, seed=7)
    eta, omega, nu = _candidates(2, 9, 7)
    old = fused.cpu_threads()
    try:
        out = []
        for n in (1, 2, 3):
            fused.set_cpu_threads(n)
            st, bp = evaluate_multipliers(*prob, eta=eta, omega=omega, nu=nu, backend="warp")
            out.append((st, bp))
    finally:
        fused.set_cpu_threads(old)
    for st, bp in out[1:]:
        for n in ("kl_prior", "kl_good", "kl_bad", "cost", "ok"):
            assert torch.equal(st[n], out[0][0][n]), n
        assert torch.equal(bp.K, out[0][1].K)
    with pytest.raises(ValueError, match="threads"):
        fused.set_cpu_threads(0)


def test_backend_argument_is_validated():
    prob = random_problem(M=1, T=5, dX=3, dU=1, seed=0)
    with pytest.raises(ValueError, match="backend"):
        dualist_update(*prob, eps=1.0, chi=1.0, xi=1.0, backend="numba")
    p32 = [o.to(dtype=torch.float32) for o in prob]
    with pytest.raises(ValueError, match="backend: 'warp' needs float64"):
        dualist_update(*p32, eps=1.0, chi=1.0, xi=1.0, backend="warp")


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_fused_sweep_cuda_equals_cpu():
    prob = random_problem(M=3, T=30, dX=5, dU=2, seed=11)
    eta, omega, nu = _candidates(3, 12, 11)
    st_c, _ = evaluate_multipliers(*prob, eta=eta, omega=omega, nu=nu, backend="warp")
    g = [o.to("cuda") for o in prob]
    st_g, bp_g = evaluate_multipliers(*g, eta=eta.cuda(), omega=omega.cuda(), nu=nu.cuda(),
                                      backend="warp")
    assert bp_g.K.is_cuda
    assert torch.equal(st_c["ok"], st_g["ok"].cpu())
    for n in ("kl_prior", "kl_good", "kl_bad", "cost"):
        assert torch.allclose(st_c[n], st_g[n].cpu(), rtol=1e-9, atol=1e-9), n


def test_last_step_dynamics_are_never_read():
    """F, f, cov at t = T-1 have no successor state: the fused kernel runs its last backward
    product and forward propagation unconditionally (no per-step selects), so FusedSweep zeroes
    that step; garbage there (here NaN, as unvalidated data might hold) changes nothing."""
    from dgps.lqg.types import LinearGaussianDynamics

    dyn, cost, prior, good, bad = random_problem(M=2, T=25, dX=5, dU=2, seed=7)
    F, f, W = dyn.F.clone(), dyn.f.clone(), dyn.cov.clone()
    F[:, -1], f[:, -1], W[:, -1] = float("nan"), float("nan"), float("nan")
    junk = LinearGaussianDynamics(F, f, W, dyn.x0_mean, dyn.x0_cov, validate=False)
    eta, omega, nu = _candidates(2, 12, 7)
    ref, bp_ref = evaluate_multipliers(dyn, cost, prior, good, bad, eta=eta, omega=omega, nu=nu,
                                       backend="torch")
    got, bp_got = evaluate_multipliers(junk, cost, prior, good, bad, eta=eta, omega=omega, nu=nu,
                                       backend="warp")
    assert int(ref["ok"].sum()) > 0 and torch.equal(ref["ok"], got["ok"])
    for n in ("kl_prior", "kl_good", "kl_bad", "cost"):
        assert torch.allclose(ref[n], got[n], rtol=1e-9, atol=1e-9), n
    ok = bp_ref.ok
    assert torch.allclose(bp_ref.K[ok], bp_got.K[ok], rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("dX,dU,n_refs", [(12, 3, 3), (4, 2, 1), (3, 1, 2)])
def test_stacked_terms_built_on_the_device_equal_stack_terms(dX, dU, n_refs):
    """FusedSweep builds the augmented cost and -log q terms in one launch; they equal
    backward.stack_terms of the torch quadratics to rounding (and the sweep's results then
    equal those of the torch-stacked terms to rounding)."""
    from dgps.lqg.backward import stack_terms
    from dgps.lqg.fused import FusedSweep
    from dgps.lqg.kl import policy_log_density_quadratic

    dyn, cost, prior, good, bad = random_problem(M=3, T=7, dX=dX, dU=dU, seed=4)
    refs = [prior, good, bad][:n_refs]
    want = stack_terms(cost, [policy_log_density_quadratic(q) for q in refs], dX)
    built = FusedSweep(dyn, cost, refs)
    got = built._keep["St"].reshape(want.shape)
    torch.testing.assert_close(got, want, rtol=1e-13, atol=1e-13)
    assert not torch.equal(got, torch.zeros_like(got))
    given = FusedSweep(dyn, cost, refs, want)
    cand = torch.tensor([0, 1, 2, 1])
    w = torch.rand(4, 1 + n_refs, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    valid = torch.ones(4, dtype=torch.bool)
    a, b = built.run(cand, w, valid), given.run(cand, w, valid)
    assert bool(a[2].all())
    for x, y in zip(a[:3], b[:3]):
        torch.testing.assert_close(x, y, rtol=1e-10, atol=1e-12)
