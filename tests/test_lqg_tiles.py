"""The block sweep kernel (dgps/lqg/_sweep_tiles.py, backend "warp_tiles") against the thread
kernel (backend "warp") and the torch reference: the same KLs, costs, gains and failure flags to
rounding, on the CPU here and on CUDA in the cuda tests."""
import glob
import json

import pytest
import torch
import warp as wp

from dgps.lqg import dualist_update, evaluate_multipliers
from dgps.lqg import fused
from tests.lqg_problems import random_problem
from tests.test_lqg_fused import _candidates

STATS = ("kl_prior", "kl_good", "kl_bad", "cost", "dual")
GAINS = ("K", "k", "cov", "logdet")


def _close(ref, got, ok, rtol=1e-9):
    for n in STATS:
        a, b = ref[0][n][ok], got[0][n][ok]
        assert torch.allclose(a, b, rtol=rtol, atol=1e-9), (n, float((a - b).abs().max()))
    for n in GAINS:
        a, b = getattr(ref[1], n), getattr(got[1], n)
        assert torch.allclose(a, b, rtol=rtol, atol=1e-10), (n, float((a - b).abs().max()))


@pytest.mark.parametrize("seed,dX,dU", [(0, 5, 2), (1, 6, 3), (2, 4, 1), (3, 12, 3)])
def test_block_kernel_equals_thread_kernel_and_torch(seed, dX, dU):
    # random multipliers: some candidates have D <= 0 or a Q_uu that is not positive definite
    # at some step, so the failure flags and the early exit are covered too
    prob = random_problem(M=3, T=30, dX=dX, dU=dU, seed=seed)
    eta, omega, nu = _candidates(3, 16, seed)
    kw = dict(eta=eta, omega=omega, nu=nu)
    ref = evaluate_multipliers(*prob, backend="torch", **kw)
    thread = evaluate_multipliers(*prob, backend="warp", **kw)
    tiles = evaluate_multipliers(*prob, backend="warp_tiles", **kw)
    ok = ref[0]["ok"]
    assert 0 < int(ok.sum()) < ok.numel()  # both outcomes occur
    assert torch.equal(tiles[0]["ok"], ok) and torch.equal(tiles[1].ok, ref[1].ok)
    _close(ref, tiles, ok)
    _close(thread, tiles, ok, rtol=1e-11)
    for n in STATS:  # failed candidates report what the thread kernel reports
        assert torch.equal(tiles[0][n][~ok], thread[0][n][~ok]), n


@pytest.mark.parametrize("with_good,with_bad", [(False, False), (True, False), (False, True)])
def test_block_kernel_with_subsets_of_references(with_good, with_bad):
    # one, two or three reference policies: the kernel's per-reference loop and term count
    dyn, cost, prior, good, bad = random_problem(M=2, T=20, dX=4, dU=2, seed=3)
    g, b = (good if with_good else None), (bad if with_bad else None)
    eta, omega, nu = _candidates(2, 8, 3)
    kw = dict(eta=eta, omega=omega, nu=nu)
    ref = evaluate_multipliers(dyn, cost, prior, g, b, backend="warp", **kw)
    got = evaluate_multipliers(dyn, cost, prior, g, b, backend="warp_tiles", **kw)
    assert torch.equal(ref[0]["ok"], got[0]["ok"])
    _close(ref, got, ref[0]["ok"], rtol=1e-11)


def test_block_kernel_skips_zero_weights_exactly():
    """omega = nu = 0 (the eta-only search): the block kernel skips those terms' loads; the
    result equals the same candidates through the torch reference."""
    prob = random_problem(M=2, T=25, dX=5, dU=2, seed=4)
    eta = torch.exp(torch.linspace(0.0, 3.0, 10, dtype=torch.float64)).repeat(2, 1)
    zero = torch.zeros_like(eta)
    ref = evaluate_multipliers(*prob, eta=eta, omega=zero, nu=zero, backend="torch")
    got = evaluate_multipliers(*prob, eta=eta, omega=zero, nu=zero, backend="warp_tiles")
    assert bool(ref[0]["ok"].all()) and torch.equal(got[0]["ok"], ref[0]["ok"])
    _close(ref, got, ref[0]["ok"])


def test_block_kernel_never_reads_the_last_steps_dynamics():
    from dgps.lqg.types import LinearGaussianDynamics

    dyn, cost, prior, good, bad = random_problem(M=2, T=25, dX=5, dU=2, seed=7)
    F, f, W = dyn.F.clone(), dyn.f.clone(), dyn.cov.clone()
    F[:, -1], f[:, -1], W[:, -1] = float("nan"), float("nan"), float("nan")
    junk = LinearGaussianDynamics(F, f, W, dyn.x0_mean, dyn.x0_cov, validate=False)
    eta, omega, nu = _candidates(2, 12, 7)
    kw = dict(eta=eta, omega=omega, nu=nu)
    ref = evaluate_multipliers(dyn, cost, prior, good, bad, backend="torch", **kw)
    got = evaluate_multipliers(junk, cost, prior, good, bad, backend="warp_tiles", **kw)
    assert int(ref[0]["ok"].sum()) > 0 and torch.equal(ref[0]["ok"], got[0]["ok"])
    _close(ref, got, ref[0]["ok"])


def test_block_kernel_options_are_validated():
    dyn, cost, prior, _, _ = random_problem(M=1, T=5, dX=3, dU=1, seed=0)
    with pytest.raises(ValueError, match="kernel"):
        fused.FusedSweep(dyn, cost, [prior], kernel="warps")
    with pytest.raises(ValueError, match="block_dim"):
        fused.FusedSweep(dyn, cost, [prior], kernel="tiles", block_dim=0)
    p32 = [o.to(dtype=torch.float32) for o in random_problem(M=1, T=5, dX=3, dU=1, seed=0)]
    with pytest.raises(ValueError, match="'warp_tiles' needs float64"):
        dualist_update(*p32, eps=1.0, chi=1.0, xi=1.0, backend="warp_tiles")
    from dgps.lqg.backends import laplace_costs, policy_expected_cost

    with pytest.raises(ValueError, match="'warp_tiles' is a sweep kernel"):
        policy_expected_cost(prior.K, prior.k, prior.cov, dyn, cost, backend="warp_tiles")
    with pytest.raises(ValueError, match="'warp_tiles' is a sweep kernel"):
        laplace_costs((prior, dyn, cost), backend="warp_tiles")


def test_cpu_tile_launches_are_serialized():
    """Warp's CPU tile kernels share one process-wide shared-memory arena: two sweeps launched
    at once from two threads must still give each its own numbers (FusedSweep serializes them)."""
    from concurrent.futures import ThreadPoolExecutor

    prob = random_problem(M=2, T=200, dX=6, dU=3, seed=8)
    eta, omega, nu = _candidates(2, 6, 8)
    kw = dict(eta=eta, omega=omega, nu=nu, backend="warp_tiles")
    alone = evaluate_multipliers(*prob, **kw)
    with ThreadPoolExecutor(2) as pool:
        outs = [f.result() for f in [pool.submit(evaluate_multipliers, *prob, **kw) for _ in range(4)]]
    for st, bp in outs:
        for n in STATS:
            assert torch.equal(st[n], alone[0][n]), n
        assert torch.equal(bp.K, alone[1].K)


@pytest.mark.parametrize("dX,dU,max_kib", [(12, 3, 48), (6, 3, 48), (38, 7, 227)])
def test_block_kernel_compiles_for_cuda_within_shared_memory(tmp_path, dX, dU, max_kib):
    """NVRTC (shipped with warp-lang) compiles the block kernel to sm_90 PTX here; its shared
    memory fits one block: under the default 48 KiB at planar3's size (dX = 12, the paper's) and a
    smaller one, under the H100's 227 KiB opt-in (which Warp requests) at arm7's (dX = 38)."""
    from warp._src import context

    from dgps.lqg import _sweep_tiles

    wp.init()
    if 90 not in (context.runtime.nvrtc_supported_archs or ()):
        pytest.skip("this warp-lang build has no NVRTC for sm_90")
    mod = _sweep_tiles.build(dX, dU, 3, 64).module
    wp.compile_aot_module(mod, arch=90, module_dir=str(tmp_path), use_ptx=True)
    assert glob.glob(str(tmp_path / "*.sm90.ptx"))
    meta = json.load(open(glob.glob(str(tmp_path / "*.meta"))[0]))
    smem = [v for k, v in meta.items() if k.endswith("forward_smem_bytes")]
    assert len(smem) == 1 and 0 < smem[0] <= max_kib * 1024, meta


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("block_dim", [32, 64, 128])
def test_block_kernel_cuda_equals_thread_kernel_on_cpu(block_dim):
    """On the GPU the block's threads really share the products (on the CPU a block is one
    thread): the numbers equal the CPU thread kernel's to rounding at every block size."""
    prob = random_problem(M=3, T=60, dX=12, dU=3, seed=11)
    eta, omega, nu = _candidates(3, 12, 11)
    ref = evaluate_multipliers(*prob, eta=eta, omega=omega, nu=nu, backend="warp")
    refs = [prob[2], prob[3], prob[4]]
    g = [o.to("cuda") for o in prob]
    sweep = fused.FusedSweep(g[0], g[1], [g[2], g[3], g[4]], kernel="tiles", block_dim=block_dim)
    thread = fused.FusedSweep(*prob[:2], refs)
    C = eta.shape[1]
    cand_m = torch.arange(3).repeat_interleave(C)
    D = eta + omega - nu
    w = torch.stack([torch.ones_like(eta), eta, omega, -nu], -1) / D.clamp_min(1e-300).unsqueeze(-1)
    valid = (D > 0).reshape(-1)
    want = thread.run(cand_m, w.reshape(-1, 4), valid, want_policy=True)
    got = sweep.run(cand_m.cuda(), w.reshape(-1, 4).cuda(), valid.cuda(), want_policy=True)
    assert int(want[2].sum()) > 0 and torch.equal(want[2], got[2].cpu())
    ok = want[2]
    torch.testing.assert_close(got[0].cpu()[ok], want[0][ok], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(got[1].cpu()[ok], want[1][ok], rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(got[3].K.cpu(), want[3].K, rtol=1e-9, atol=1e-10)
    assert ref[0]["ok"].any()
