"""Fitted dynamics (dgps.dynamics.fitted): NIW posterior, conditioning, convergence, N = 2 safety."""
import pytest
import torch

from dgps.dynamics.fitted import (FittedDynamics, condition_gaussian, fit_initial_state, fitted_config,
                               niw_joint_posterior)
from dgps.task.sampling import SampleBatch

DT = torch.float64
M, T, dX, dU = 2, 5, 3, 2


def _system(seed=0):
    """Time-varying linear-Gaussian system: F [M, T, dX, dX+dU], f [M, T, dX], W [dX, dX]."""
    g = torch.Generator().manual_seed(seed)
    F = torch.cat([0.9 * torch.eye(dX, dtype=DT).expand(M, T, dX, dX)
                   + 0.1 * torch.randn(M, T, dX, dX, generator=g, dtype=DT),
                   0.5 * torch.randn(M, T, dX, dU, generator=g, dtype=DT)], -1)
    f = 0.2 * torch.randn(M, T, dX, generator=g, dtype=DT)
    A = 0.2 * torch.randn(dX, dX, generator=g, dtype=DT)
    W = A @ A.T + 0.05 * torch.eye(dX, dtype=DT)
    return F, f, W


def _rollouts(F, f, W, N, seed):
    g = torch.Generator().manual_seed(seed)
    Lw = torch.linalg.cholesky(W)
    x = torch.zeros(M, N, T, dX, dtype=DT)
    u = torch.randn(M, N, T, dU, generator=g, dtype=DT)
    x[:, :, 0] = 1.0 + 0.3 * torch.randn(M, N, dX, generator=g, dtype=DT)
    for t in range(T - 1):
        z = torch.cat([x[:, :, t], u[:, :, t]], -1)
        noise = torch.randn(M, N, dX, generator=g, dtype=DT) @ Lw.T
        x[:, :, t + 1] = torch.einsum("mij,mnj->mni", F[:, t], z) + f[:, t, None] + noise
    return SampleBatch(x, u, torch.zeros(M, N, T, dtype=DT))


CFG = dict(n_clusters=4, min_samples_per_cluster=20, em_iters=30, max_gmm_points=4000)


def test_converges_to_true_system_as_n_grows():
    F, f, W = _system()
    errs = []
    for N in (30, 3000):
        dyn = FittedDynamics(fitted_config(**CFG)).update(_rollouts(F, f, W, N, seed=N))
        errs.append(((dyn.F[:, :-1] - F[:, :-1]).abs().max(), (dyn.f[:, :-1] - f[:, :-1]).abs().max(),
                     (dyn.cov[:, :-1] - W).abs().max()))
    (eF0, ef0, eW0), (eF1, ef1, eW1) = errs
    # Monte-Carlo error ~ 1/sqrt(N): at N = 3000 about 0.02-0.04 in the worst entry
    assert eF1 < 0.08 and ef1 < 0.08 and eW1 < 0.02
    assert eF1 < 0.5 * eF0 and eW1 < 0.5 * eW0


def test_well_posed_with_two_samples():
    F, f, W = _system(1)
    fd = FittedDynamics(fitted_config(**CFG))
    for it in range(3):  # builds a buffer of a few iterations, as in the algorithm
        dyn = fd.update(_rollouts(F, f, W, 2, seed=10 + it))
    for t in (dyn.F, dyn.f, dyn.cov, dyn.x0_mean, dyn.x0_cov):
        assert torch.isfinite(t).all()
    assert (torch.linalg.eigvalsh(dyn.cov) > 0).all()
    assert (torch.linalg.eigvalsh(dyn.x0_cov) > 0).all()
    assert dyn.F.shape == (M, T, dX, dX + dU) and dyn.cov.shape == (M, T, dX, dX)
    assert sum(b.shape[1] for b in fd._buf_z) <= fd.config.max_buffer_samples


def test_condition_gaussian_inverts_joint():
    F, f, W = _system(2)
    g = torch.Generator().manual_seed(0)
    A = torch.randn(M, T, dX + dU, dX + dU, generator=g, dtype=DT)
    Sz = A @ A.mT + 0.1 * torch.eye(dX + dU, dtype=DT)
    mz = torch.randn(M, T, dX + dU, generator=g, dtype=DT)
    mean = torch.cat([mz, torch.einsum("mtij,mtj->mti", F, mz) + f], -1)
    sigma = torch.cat([torch.cat([Sz, Sz @ F.mT], -1), torch.cat([F @ Sz, F @ Sz @ F.mT + W], -1)], -2)
    Fh, fh, Wh = condition_gaussian(mean, sigma, dX + dU, reg=0.0)
    assert torch.allclose(Fh, F, atol=1e-9) and torch.allclose(fh, f, atol=1e-9)
    assert torch.allclose(Wh, W.expand_as(Wh), atol=1e-9)


def test_niw_posterior_formula_and_limits():
    g = torch.Generator().manual_seed(3)
    N, S, D = 4, 2, 3
    z = torch.randn(1, N, S, D, generator=g, dtype=DT)
    w = torch.tensor([[1.0, 1.0, 0.0, 1.0]], dtype=DT)  # sample 2 excluded
    mu0 = torch.randn(1, S, D, generator=g, dtype=DT)
    B = torch.randn(1, S, D, D, generator=g, dtype=DT)
    phi = B @ B.mT + torch.eye(D, dtype=DT)
    s = 2.0
    mean, sig = niw_joint_posterior(z, w, mu0, phi, s)
    zk = z[0, [0, 1, 3]]  # [3, S, D]
    n = 3
    zbar = zk.mean(0)
    emp = torch.einsum("nsi,nsj->sij", zk - zbar, zk - zbar) / n
    d = zbar - mu0[0]
    ref = (s * phi[0] + n * emp + n * s / (n + s) * d[:, :, None] * d[:, None, :]) / (n + s)
    assert torch.allclose(mean[0], zbar, atol=1e-12) and torch.allclose(sig[0], ref, atol=1e-12)
    # strength 0: the sample moments; no valid sample: the prior
    _, sig0 = niw_joint_posterior(z, w, mu0, phi, 0.0)
    assert torch.allclose(sig0[0], emp, atol=1e-12)
    meanp, sigp = niw_joint_posterior(z, torch.zeros_like(w), mu0, phi, s)
    assert torch.allclose(meanp, mu0) and torch.allclose(sigp, phi)


def test_initial_state_fit():
    g = torch.Generator().manual_seed(4)
    x0 = torch.randn(2, 3, 4, generator=g, dtype=DT)
    valid = torch.tensor([[True, True, True], [True, False, True]])
    mean, cov = fit_initial_state(x0, valid, 1e-3)
    ref1 = torch.stack([x0[1, 0], x0[1, 2]])
    assert torch.allclose(mean[1], ref1.mean(0))
    assert torch.allclose(cov[1], torch.cov(ref1.T, correction=0) + 1e-3 * torch.eye(4, dtype=DT))
    assert (torch.linalg.eigvalsh(cov) >= 1e-3 - 1e-12).all()


def test_invalid_samples_are_excluded():
    F, f, W = _system(5)
    s = _rollouts(F, f, W, 20, seed=5)
    x = torch.cat([s.x, torch.full((M, 1, T, dX), float("nan"), dtype=DT)], 1)
    u = torch.cat([s.u, torch.zeros(M, 1, T, dU, dtype=DT)], 1)
    valid = torch.cat([torch.ones(M, 20, dtype=torch.bool), torch.zeros(M, 1, dtype=torch.bool)], 1)
    bad = SampleBatch(x, u, torch.zeros(M, 21, T, dtype=DT), valid)
    cfg = fitted_config(**CFG, strength=0.0)  # no prior: the fit must equal the clean one
    ref = FittedDynamics(cfg).update(s)
    out = FittedDynamics(cfg).update(bad)
    assert torch.isfinite(out.F).all()
    assert torch.allclose(out.F, ref.F, atol=1e-9) and torch.allclose(out.cov, ref.cov, atol=1e-9)
    assert torch.allclose(out.x0_cov, ref.x0_cov, atol=1e-12)


def test_state_dict_round_trip_reproduces_next_fit():
    F, f, W = _system(6)
    a = FittedDynamics(fitted_config(**CFG))
    a.update(_rollouts(F, f, W, 3, seed=1))
    b = FittedDynamics(fitted_config(**CFG))
    b.load_state_dict(a.state_dict())
    nxt = _rollouts(F, f, W, 3, seed=2)
    da, db = a.update(nxt), b.update(nxt)
    assert torch.equal(da.F, db.F) and torch.equal(da.cov, db.cov)


def test_bad_config_and_input_raise():
    with pytest.raises(ValueError, match="n_clusters"):
        fitted_config(n_clusters=0)
    F, f, W = _system(7)
    s = _rollouts(F, f, W, 2, seed=0)
    short = SampleBatch(s.x[:, :, :1], s.u[:, :, :1], s.cost[:, :, :1])
    with pytest.raises(ValueError, match="T >= 2"):
        FittedDynamics().update(short)


def test_per_condition_prior_fits_one_mixture_per_condition():
    F, f, W = _system(8)
    fd = FittedDynamics(fitted_config(**CFG, per_condition_prior=True))
    dyn = fd.update(_rollouts(F, f, W, 3, seed=8))
    assert fd.gmm.B == M and torch.isfinite(dyn.F).all()
    assert (torch.linalg.eigvalsh(dyn.cov) > 0).all()


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu():
    F, f, W = _system(9)
    s = _rollouts(F, f, W, 6, seed=9)
    ref = FittedDynamics(fitted_config(**CFG)).update(s)
    out = FittedDynamics(fitted_config(**CFG)).update(s.to("cuda"))
    assert out.F.device.type == "cuda"
    assert torch.allclose(out.F.cpu(), ref.F, atol=1e-6) and torch.allclose(out.cov.cpu(), ref.cov, atol=1e-6)


@pytest.mark.slow
def test_paper_size_fit_is_well_posed():
    # M = 4, N = 6, T = 500, dX = 12, dU = 3 (planar task), three iterations of buffer growth
    g = torch.Generator().manual_seed(0)
    Mp, Np, Tp, dXp, dUp = 4, 6, 500, 12, 3
    Sk = torch.randn(dXp, dXp, generator=g, dtype=DT)
    A = torch.matrix_exp(0.02 * (Sk - Sk.T)) * 0.995
    Bm = 0.1 * torch.randn(dXp, dUp, generator=g, dtype=DT)
    fd = FittedDynamics()
    for it in range(3):
        x = torch.zeros(Mp, Np, Tp, dXp, dtype=DT)
        u = 0.3 * torch.randn(Mp, Np, Tp, dUp, generator=g, dtype=DT)
        x[:, :, 0] = 1.0
        for t in range(Tp - 1):
            x[:, :, t + 1] = (x[:, :, t] @ A.T + u[:, :, t] @ Bm.T
                              + 0.01 * torch.randn(Mp, Np, dXp, generator=g, dtype=DT))
        dyn = fd.update(SampleBatch(x, u, torch.zeros(Mp, Np, Tp, dtype=DT)))
    assert (torch.linalg.eigvalsh(dyn.cov) > 0).all() and torch.isfinite(dyn.F).all()
    # the dynamics are well identified here: F_t close to [A, B] in the middle of the horizon
    assert (dyn.F[:, 100:400] - torch.cat([A, Bm], 1)).abs().mean() < 0.05


@pytest.mark.parametrize("per_condition", [False, True])
def test_posterior_in_blocks_of_conditions_equals_one_block(monkeypatch, per_condition):
    # FittedDynamics.update fits the per-(m, t) posterior in blocks of conditions (memory at
    # M = 1024); one condition per block must give the one-block result
    import dgps.dynamics.fitted as dfit

    F, f, W = _system(9)
    samples = _rollouts(F, f, W, 4, seed=9)
    fits = []
    for elems in (dfit._POSTERIOR_BLOCK_ELEMS, 1):
        monkeypatch.setattr(dfit, "_POSTERIOR_BLOCK_ELEMS", elems)
        fd = FittedDynamics(fitted_config(**CFG, per_condition_prior=per_condition))
        fits.append(fd.update(samples))
    for name in ("F", "f", "cov", "x0_mean", "x0_cov"):
        assert torch.allclose(getattr(fits[0], name), getattr(fits[1], name), rtol=1e-12, atol=1e-14), name
