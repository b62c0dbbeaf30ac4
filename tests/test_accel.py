"""The `accel` seam (dgps/run/accel.py): each accelerated piece against its torch reference, quantity
by quantity, the config group that picks them, and the loop end to end on the references."""
import csv
import math
import os
import subprocess
import sys

import pytest
import torch

from dgps.config import ConfigError
from tests.loop_helpers import small_config

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))


# ---------------------------------------------------------------------------------------------
# the config group
# ---------------------------------------------------------------------------------------------
def test_accel_group_picks_the_implementations():
    from dgps.run.accel import accel_for

    default, none = small_config().accel, small_config("accel=none").accel
    assert (default.name, default.sweep, default.expected_cost, default.rollouts, default.supervised) == \
        ("cpu", "warp", "warp", "kernels", "packed")
    assert (none.name, none.sweep, none.expected_cost, none.rollouts, none.supervised) == \
        ("none", "torch", "torch", "steps", "plain")
    a = accel_for(none)
    assert (a.sweep, a.expected_cost, a.rollouts.name, a.supervised.name, a.warp_fk) == \
        ("torch", "torch", "steps", "plain", False)
    assert accel_for(default).warp_fk
    mixed = small_config("accel.sweep=torch").accel  # one piece alone
    assert (mixed.name, mixed.sweep, mixed.rollouts) == ("cpu", "torch", "kernels")


@pytest.mark.parametrize("override,field,allowed", [
    ("accel.name=fast", "accel.name", "none, cpu, gpu"),
    ("accel.sweep=numba", "accel.sweep", "torch, warp, warp_tiles"),
    ("accel.expected_cost=numpy", "accel.expected_cost", "torch, warp"),
    ("accel.rollouts=fused", "accel.rollouts", "steps, kernels"),
    ("accel.supervised=sgd", "accel.supervised", "plain, packed, graphed"),
])
def test_bad_accel_values_name_the_field_and_the_allowed_values(override, field, allowed):
    with pytest.raises(ConfigError, match=f"^config error: {field} = .*allowed: {allowed}$"):
        small_config(override)


@pytest.mark.skipif(torch.cuda.is_available(), reason="the error path of a machine without CUDA")
def test_accel_gpu_without_cuda_is_a_config_error():
    with pytest.raises(ConfigError, match="^config error: accel.name = 'gpu': CUDA is not available"):
        small_config("accel=gpu")


def test_accel_gpu_selects_cuda_and_refuses_the_cpu():
    from dgps.config import AccelConfig, _check_accel, compose_dict

    cfg = compose_dict(["accel=gpu"])  # composed, not validated (no CUDA here)
    assert cfg.device == "cuda" and cfg.accel.name == "gpu" and cfg.accel.sweep == "warp"
    if torch.cuda.is_available():
        gpu = AccelConfig(name="gpu", sweep="warp", expected_cost="warp", rollouts="kernels", supervised="packed")
        with pytest.raises(ConfigError, match="^config error: accel.name = 'gpu': runs on the GPU: needs device=cuda"):
            _check_accel(gpu, "cpu")


# ---------------------------------------------------------------------------------------------
# the LQG pieces (tests/test_lqg_fused.py and test_lqg_forward.py compare the two on many more
# problems; here each through its interface)
# ---------------------------------------------------------------------------------------------
def test_sweep_backends_agree_on_a_problem_and_its_subsets():
    """TorchSweep and WarpSweep, also on `select`ed subsets without bad (the fused sweep keeps the
    root's arrays there). Tolerance: the same float64 arithmetic summed in other orders (1e-9,
    as tests/test_lqg_fused.py)."""
    from dgps.lqg.dual import _Problem
    from tests.lqg_problems import random_problem

    prob = random_problem(M=3, T=20, dX=4, dU=2, seed=1)
    z = torch.full((3,), 5.0, dtype=torch.float64)
    g = torch.Generator().manual_seed(0)
    eta = torch.exp(torch.randn(3, 6, generator=g, dtype=torch.float64)) + 1.0
    omega = 0.1 * torch.rand(3, 6, generator=g, dtype=torch.float64)
    nu = 0.2 * torch.rand(3, 6, generator=g, dtype=torch.float64)
    ps = {b: _Problem(*prob, z, z, z, backend=b) for b in ("torch", "warp", "warp_tiles")}
    assert {b: p.backend for b, p in ps.items()} == {"torch": "torch", "warp": "warp", "warp_tiles": "warp_tiles"}
    idx = torch.tensor([2, 0])
    for sub in (lambda p: p, lambda p: p.select(idx), lambda p: p.select(idx, drop_bad=True)):
        (a, pa), *fast = (sub(p).evaluate(eta[:len(sub(p).eps)], omega[:len(sub(p).eps)], nu[:len(sub(p).eps)])
                          for p in ps.values())
        for b, pb in fast:
            assert torch.equal(a["ok"], b["ok"]) and bool(a["ok"].any())
            for n in ("kl_prior", "kl_good", "kl_bad", "cost", "dual"):
                ok = a["ok"]
                torch.testing.assert_close(a[n][ok], b[n][ok], rtol=1e-9, atol=1e-9, msg=n)
            for n in ("K", "k", "cov"):
                torch.testing.assert_close(getattr(pa, n), getattr(pb, n), rtol=1e-9, atol=1e-10, msg=n)


def test_expected_cost_implementations_agree():
    """`laplace_expected_cost` (reference) and `warp_expected_cost`, and `laplace_costs` on each.
    Tolerance: float64, the kernel sums the trace terms in its own order (1e-11 relative, as
    tests/test_lqg_forward.py)."""
    from dgps.lqg.backends import expected_cost_backend
    from dgps.lqg.forward import laplace_expected_cost
    from tests.lqg_problems import random_problem
    from dgps.lqg.backends import laplace_costs

    dyn, cost, prior, good, _ = random_problem(M=3, T=15, dX=5, dU=2, seed=2)
    assert expected_cost_backend("torch") is laplace_expected_cost
    for pol in (prior, good):
        ref = laplace_expected_cost(pol.K, pol.k, pol.cov, dyn, cost)
        got = expected_cost_backend("warp")(pol.K, pol.k, pol.cov, dyn, cost)
        torch.testing.assert_close(got, ref, rtol=1e-11, atol=0)
    a = laplace_costs((prior, dyn, cost), (good, dyn, cost), backend="torch")
    b = laplace_costs((prior, dyn, cost), (good, dyn, cost), backend="warp")
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=1e-11, atol=0)


def test_reference_modules_import_no_kernel():
    """The readable references know nothing of Warp: the dispatch lives in dgps.lqg.backends."""
    import ast

    kernel_layer = ("warp", "dgps.lqg.fused", "dgps.lqg._cost_kernels", "dgps.lqg._sweep_kernels",
                    "dgps.lqg._native", "dgps.task.rollout_kernels", "dgps.policy.packed_adam")
    for rel in ("dgps/lqg/backward.py", "dgps/lqg/forward.py", "dgps/lqg/kl.py", "dgps/lqg/sweep.py",
                "dgps/lqg/dual_reference.py"):
        tree = ast.parse(open(os.path.join(ROOT, rel)).read())
        names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        names += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
        names += [f"{n.module}.{a.name}" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names]
        bad = [m for m in names if any(m == k or m.startswith(k + ".") for k in kernel_layer)]
        assert not bad, f"{rel} imports {bad}"


# ---------------------------------------------------------------------------------------------
# the paper's dual scheme against the batched solver
# ---------------------------------------------------------------------------------------------
def test_paper_dual_scheme_and_dualist_update_agree():
    """`dual_reference.reference_update` (bisection of eta, then projected Adam on the dual, one
    pass at a time) and `dualist_update` solve the same concave dual. The MDGPS step (eta alone)
    is determined by KL_prior = eps: at tolerance 1e-3 both find the same eta to 1 percent.
    With good and bad both stop inside the bounds' tolerance band (10 percent, relative), where
    the multipliers are flat directions of the problem (the reference stops at the first pass
    inside, the batched solver at a KKT point of the box), so only the KLs are compared: each
    meets its bound to the tolerance, and the two agree to twice it."""
    from bench.lqg import make_problem
    from dgps.lqg import dualist_update
    from dgps.lqg.dual_reference import TOL, reference_update

    prob, eps, chi, xi = make_problem(2, "cpu", T=20, dX=4, dU=2)
    plain = (*prob[:3], None, None)
    r = reference_update(plain, eps, None, None, tol=1e-3)
    b = dualist_update(*plain, eps=eps, kl_tol=1e-3, backend="torch")
    assert r["omega"] == r["nu"] == [0.0, 0.0]
    torch.testing.assert_close(torch.tensor(r["eta"], dtype=torch.float64), b.eta, rtol=1e-2, atol=0)
    torch.testing.assert_close(torch.tensor(r["kl_prior"], dtype=torch.float64), eps, rtol=1e-3, atol=0)
    torch.testing.assert_close(b.kl_prior, eps, rtol=1e-3, atol=0)

    r = reference_update(prob, eps, chi, xi, backend="torch")
    b = dualist_update(*prob, eps=eps, chi=chi, xi=xi, backend="torch")
    assert bool(b.feasible.all()) and max(r["passes"]) < 500
    for n, bound in (("kl_prior", eps), ("kl_good", chi), ("kl_bad", xi)):
        ref = torch.tensor(r[n], dtype=torch.float64)
        got = getattr(b, n)
        for kl in (ref, got):
            if n == "kl_prior":
                assert bool(((kl - bound).abs() <= TOL * bound).all()), (n, kl, bound)
            elif n == "kl_good":
                assert bool((kl <= bound * (1 + TOL)).all()), (n, kl, bound)
            else:
                assert bool((kl >= bound * (1 - TOL)).all()), (n, kl, bound)
        torch.testing.assert_close(got, ref, rtol=2 * TOL, atol=0, msg=n)
    for v in (r["omega"], r["nu"], b.omega.tolist(), b.nu.tolist()):  # inside the box
        assert all(x >= 0 for x in v)
    assert all(w <= 0.1 for w in r["omega"] + b.omega.tolist()) and all(v <= 2.0 for v in r["nu"] + b.nu.tolist())


# ---------------------------------------------------------------------------------------------
# rollouts
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def comp():
    from dgps.algo.components import build

    return build(small_config("pipeline=false"))


def _assert_rollouts_close(ref, got, atol):
    assert torch.equal(ref.finite, got.finite) and bool(ref.finite.all())
    for n in ("x", "u", "q", "qd"):
        a, b = getattr(ref, n), getattr(got, n)
        assert a.shape == b.shape, n
        torch.testing.assert_close(b, a, rtol=0, atol=atol, msg=n)


def test_rollout_engines_agree(comp):
    """StepRollouts (sim.step per step, torch features with pytorch-kinematics, torch controller)
    against KernelRollouts (features, FK and controller in Warp) for each kind of controller.
    The physics step is the same kernel in both. Tolerances: float64 features summed in another
    order and two FKs that agree to 1e-12 (tests/test_robots.py): 1e-11 for the linear-Gaussian
    and torch controllers; the network runs in float32 (the kernel sums each product in order,
    torch in its own blocks), and its rounding carries into the states: 1e-5."""
    from dgps.algo.mdgps import initial_state
    from dgps.task.rollouts import KernelRollouts, StepRollouts
    from dgps.task.sampling import initial_joint_state, linear_gaussian_offset

    ref_task = comp.task.with_fk(None, "cpu")  # pytorch-kinematics: what accel=none builds
    steps, kernels = StepRollouts(), KernelRollouts()
    local, N, T = initial_state(comp).local, 2, 12
    ids = comp.train_ids.repeat_interleave(N)
    g = torch.Generator().manual_seed(0)
    rep = lambda t: t.repeat_interleave(N, 0)[:, :T]  # noqa: E731
    K = rep(local.K)
    offset = linear_gaussian_offset(rep(local.k), rep(local.chol),
                                    torch.randn(len(ids), T, local.dU, generator=g, dtype=torch.float64))
    q0, qd0 = initial_joint_state(comp, comp.train_ids, N)
    _assert_rollouts_close(steps.linear_gaussian(comp.sim, ref_task, ids, q0, qd0, K, offset),
                           kernels.linear_gaussian(comp.sim, comp.task, ids, q0, qd0, K, offset), 1e-11)
    all_ids = torch.arange(len(comp.task.conditions))
    q1, qd1 = initial_joint_state(comp, all_ids, 1)
    shift = torch.tensor([0.3, -0.2, 0.1], dtype=torch.float64)
    act = lambda t, x: -0.05 * x[:, :3] + shift  # noqa: E731
    _assert_rollouts_close(steps.controlled(comp.sim, ref_task, all_ids, q1, qd1, T, act),
                           kernels.controlled(comp.sim, comp.task, all_ids, q1, qd1, T, act), 1e-11)
    pol = comp.policy
    with torch.no_grad():
        pol.set_standardization(torch.randn(50, pol.dX, generator=g, dtype=torch.float64), force=True)
        _assert_rollouts_close(steps.network(comp.sim, ref_task, all_ids, q1, qd1, T, pol),
                               kernels.network(comp.sim, comp.task, all_ids, q1, qd1, T, pol), 1e-5)


# ---------------------------------------------------------------------------------------------
# the supervised step
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 1e-5)])
def test_supervised_trainers_agree(dtype, tol):
    """PlainAdamTrainer (opt.step() of torch's fused Adam per minibatch) against PackedAdamTrainer
    (parameters and moments in one vector) with the same optimizer, over two calls (fresh, then
    warm Adam state). Tolerances: the same elementwise Adam; the packed loop folds the bias into
    the products, so sums differ in order: 1e-12 in float64, 1e-5 in float32 (the loop's)."""
    from dgps.policy.network import GlobalPolicy, PackedAdamTrainer, PlainAdamTrainer, make_optimizer, supervised_step

    g = torch.Generator().manual_seed(3)
    x = torch.randn(40, 6, generator=g, dtype=torch.float64)
    mu = torch.randn(40, 2, generator=g, dtype=torch.float64)
    A = torch.randn(40, 2, 2, generator=g, dtype=torch.float64)
    P = A @ A.mT + 0.2 * torch.eye(2, dtype=torch.float64)
    nets = [GlobalPolicy(6, 2, hidden=(8, 5), dtype=dtype) for _ in range(2)]
    nets[1].load_state_dict(nets[0].state_dict())
    opts = [make_optimizer(n, lr=1e-2) for n in nets]
    for call in range(2):
        losses = [supervised_step(n, x, mu, P, iterations=12, batch_size=16, optimizer=o, trainer=tr,
                                  generator=torch.Generator().manual_seed(call))
                  for n, o, tr in zip(nets, opts, (PlainAdamTrainer(), PackedAdamTrainer()))]
        torch.testing.assert_close(losses[1], losses[0], rtol=tol, atol=tol)
        for a, b in zip(nets[0].parameters(), nets[1].parameters()):
            torch.testing.assert_close(b, a, rtol=tol, atol=tol)
            sa, sb = opts[0].state[a], opts[1].state[b]
            assert float(sa["step"]) == float(sb["step"]) == 12 * (call + 1)
            for k in ("exp_avg", "exp_avg_sq"):
                torch.testing.assert_close(sb[k], sa[k], rtol=tol, atol=tol)


# ---------------------------------------------------------------------------------------------
# the loop end to end
# ---------------------------------------------------------------------------------------------
TINY = ["iterations=2", "horizon=40", "samples=3", "task.policy.iterations=50", "record=false",
        "figures=false", "progress=false"]


def _rows(path):
    with open(path) as fh:
        return [{k: v for k, v in r.items() if not k.startswith("seconds")} for r in csv.DictReader(fh)]


def test_accel_none_runs_the_loop_with_the_default_metrics(tmp_path):
    """`python -m dgps.train accel=none` (every piece on its torch reference) against the default
    path (accel=cpu) on a tiny run: every metric within 1e-5 relative. Not bitwise (float64 sums
    in other orders, the network's float32 rounding in the rollouts); after two iterations the
    largest difference seen is about 1e-7, so 1e-5 leaves room and still catches a wrong piece
    (a different sweep, cost or rollout moves the metrics at 1e-2 or more)."""
    from dgps.run.runner import run

    run(small_config(*TINY, base=[]), tmp_path / "cpu")
    p = subprocess.run([sys.executable, "-m", "dgps.train", "accel=none", *TINY,
                        f"hydra.run.dir={tmp_path / 'none'}"], capture_output=True, text=True, cwd=ROOT,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    differ = _close_metrics(tmp_path / "cpu", tmp_path / "none")
    assert differ > 0  # the references ran: not bitwise the kernels' numbers


def test_block_sweep_kernel_runs_the_loop_with_the_default_metrics(tmp_path):
    """accel.sweep=warp_tiles (the block sweep kernel, for the GPU) against the thread kernel
    (accel=cpu) on the same tiny run: every metric within 1e-5 relative (the kernels agree to
    1e-11 on one sweep, tests/test_lqg_tiles.py; the loop's float32 network amplifies that)."""
    from dgps.run.runner import run

    run(small_config(*TINY, base=[]), tmp_path / "thread")
    run(small_config(*TINY, "accel.sweep=warp_tiles", base=[]), tmp_path / "tiles")
    assert _close_metrics(tmp_path / "thread", tmp_path / "tiles") > 0  # the block kernel ran


def _close_metrics(dir_a, dir_b) -> int:
    """Assert two runs' metrics.csv rows agree to 1e-5 relative; the number of values that differ."""
    a, b = _rows(dir_a / "metrics.csv"), _rows(dir_b / "metrics.csv")
    assert len(a) == len(b) == 2 and a[0].keys() == b[0].keys()
    differ = 0
    for ra, rb in zip(a, b):
        for k, va in ra.items():
            vb = rb[k]
            try:
                fa, fb = float(va), float(vb)
            except ValueError:
                assert va == vb, k
                continue
            if math.isnan(fa):
                assert math.isnan(fb), k
                continue
            assert math.isclose(fa, fb, rel_tol=1e-5, abs_tol=1e-9), (k, va, vb)
            differ += fa != fb
    return differ
