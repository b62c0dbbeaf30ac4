"""dynamics=numdiff: central differences of the simulator, otherwise the analytic model (dgps/dynamics/numdiff.py)."""
import os
import subprocess
import sys

import pytest
import torch

from dgps.dynamics.analytic import AnalyticDynamics
from dgps.dynamics.numdiff import NumDiffDynamics
from dgps.algo.components import build
from dgps.algo.mdgps import initial_state
from dgps.task.sampling import sample_local
from dgps.dynamics.central_differences import central_jacobian, step_jacobians
from tests.loop_helpers import small_config


def _rel(X, ref):
    return ((X - ref).abs().max() / ref.abs().max()).item()


def test_central_jacobian_exact_on_a_quadratic_and_batched_equals_looped():
    gen = torch.Generator().manual_seed(0)
    A = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    x = torch.randn(5, 3, generator=gen, dtype=torch.float64)
    f = lambda z: z @ A.T + 0.5 * (z ** 2).sum(-1, keepdim=True)  # noqa: E731
    want = A.expand(5, 4, 3) + x[:, None, :]
    looped = central_jacobian(f, x, 1e-4)  # [5, 4, 3]: per row of the batch
    batched = central_jacobian(f, x, 1e-4, batched=True)
    torch.testing.assert_close(looped, want, rtol=0, atol=1e-9)
    torch.testing.assert_close(batched, want, rtol=0, atol=1e-9)
    scalar = central_jacobian(lambda z: (z ** 2).sum(-1), x, 1e-4)  # a scalar per point: the gradient
    torch.testing.assert_close(scalar, 2 * x, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="eps"):
        central_jacobian(f, x, 0.0)


def test_numdiff_model_equals_the_analytic_model_on_planar3_samples():
    comp = build(small_config("horizon=40", "samples=3", "dynamics=numdiff"))
    assert isinstance(comp.dynamics_model, NumDiffDynamics) and comp.dynamics_model.eps == 1e-6
    samples, _ = sample_local(comp, initial_state(comp).local, 0)
    lim = comp.sim.torque_limit.to(samples.u)
    samples.u.clamp_(-0.8 * lim, 0.8 * lim)  # off the torque clip's kink, where one-sided slopes differ
    jac = lambda q, qd, c: comp.task.state_jacobian(q, qd, c)  # noqa: E731
    analytic = AnalyticDynamics(comp.sim, jac, comp.robot.n_joints, comp.train_ids)
    Fx_a, Fu_a = analytic.jacobians(samples)
    Fx_n, Fu_n = comp.dynamics_model.jacobians(samples)
    assert _rel(Fx_n, Fx_a) < 1e-6 and _rel(Fu_n, Fu_a) < 1e-6
    dn, da = comp.dynamics_model.update(samples), analytic.update(samples)
    for name in ("F", "f", "cov", "x0_mean", "x0_cov"):
        assert _rel(getattr(dn, name), getattr(da, name)) < 1e-6, name
    # the simulator's Jacobians themselves
    q = samples.x[0, :, :5, :3].reshape(-1, 3).contiguous()
    qd = samples.x[0, :, :5, 3:6].reshape(-1, 3).contiguous()
    u = samples.u[0, :, :5].reshape(-1, 3).contiguous()
    A, B = comp.sim.linearize(q, qd, u)
    An, Bn = step_jacobians(comp.sim.step, q, qd, u)
    assert _rel(An, A) < 1e-6 and _rel(Bn, B) < 1e-6


def test_numdiff_refuses_bad_arguments():
    comp = build(small_config("horizon=6", "samples=2"))
    jac = lambda q, qd, c: comp.task.state_jacobian(q, qd, c)  # noqa: E731
    with pytest.raises(ValueError, match="eps"):
        NumDiffDynamics(comp.sim, jac, 3, comp.train_ids, eps=0.0)


def test_train_runs_with_numdiff_dynamics(tmp_path):
    p = subprocess.run(
        [sys.executable, "-m", "dgps.train", "dynamics=numdiff", "iterations=2", "horizon=40", "samples=3",
         "task.policy.iterations=50", "record=false", "figures=false", "progress=false",
         f"hydra.run.dir={tmp_path}/run"],
        capture_output=True, text=True, timeout=600, env=dict(os.environ))
    assert p.returncode == 0, p.stderr[-3000:]
    assert (tmp_path / "run" / "metrics.csv").is_file()
    assert len((tmp_path / "run" / "metrics.csv").read_text().strip().splitlines()) == 3  # header + 2 iterations
