"""Integrator properties of `ArmDynamics.step`/`rollout`: energy, damping, limits, clipping, rollouts.

Energy drift bound (derivation in physics/dynamics.py): with no damping and no torque, one substep
of the velocity-then-position update changes E = 0.5 qd^T M qd + V by h^2 e2(q, qd) + O(h^3) (the
O(h) term is qd^T (M qdd + c + g) - 0.5 qd^T Mdot qd = 0 by the skew symmetry of Mdot - 2C), so
over a time t the drift is |E(t) - E(0)| <= t h max|e2| + O(h^2): first order in h. The tests check
that bound's content: the drift halves (within 10 %) when h halves. A model error (bias forces not
consistent with M and V) would leave an h-independent drift and fail this.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from physics import ArmDynamics
from robots import load_robot

F64 = torch.float64


def undamped(robot):
    return dataclasses.replace(robot, joint_damping_np=np.zeros(robot.n_joints))


CASES = {
    # robot, q0, qd0, control steps: arm7 is a chaotic multi-pendulum undamped, so keep it short
    "planar3": ([-1.57, 0.35, 0.03], 2.0, 100),
    "arm7": ([0.3, 0.5, 0.2, 0.8, 0.1, 0.3, 0.2], 0.0, 10),
}


@pytest.mark.parametrize("name", list(CASES))
def test_energy_drift_first_order_without_damping(name):
    robot = undamped(load_robot(name))
    q0, v0, T = CASES[name]
    q0 = torch.tensor([q0], dtype=F64)
    qd0 = torch.full_like(q0, v0)
    tau = torch.zeros(1, T, robot.n_joints, dtype=F64)
    drift = []
    for substeps in (30, 60):
        dyn = ArmDynamics(robot, dt=0.03, substeps=substeps, joint_limits=False)
        q, qd = dyn.rollout(q0, qd0, tau)
        E = dyn.energy(q[0], qd[0])
        drift.append((E - E[0]).abs().max().item())
        kinetic = 0.5 * torch.einsum("ti,tij,tj->t", qd[0], dyn.mass_matrix(q[0]), qd[0]).max().item()
        assert drift[-1] < 0.03 * kinetic * 30 / substeps  # measured: 1.3 % (planar3), 1.4 % (arm7) at 30
    assert 1.8 < drift[0] / drift[1] < 2.2, drift


@pytest.mark.parametrize("name", ["planar3", "arm7"])
@pytest.mark.parametrize("substeps", [1, 30])
def test_damped_energy_decreases_monotonically(name, substeps):
    """With damping and zero torque E decreases every control step, even at one substep per 0.03 s
    (the implicit damping keeps the stiff planar arm stable where explicit Euler diverges)."""
    robot = load_robot(name)
    dyn = ArmDynamics(robot, dt=0.03, substeps=substeps)
    n = robot.n_joints
    q0 = torch.tensor([CASES[name][0]], dtype=F64)
    q, qd = dyn.rollout(q0, torch.full((1, n), 1.0, dtype=F64), torch.zeros(1, 200, n, dtype=F64))
    E = dyn.energy(q[0], qd[0])
    assert torch.all(E.diff() < 0)
    if name == "planar3":  # no gravity: the arm comes to rest (arm7 still swings after 6 s)
        assert qd[0, -1].abs().max() < 0.05


def test_explicit_euler_would_be_unstable_at_one_substep():
    """Why damping is implicit: planar3's fastest damped mode has |1 - h d / m| > 1 at h = 0.03 s."""
    robot = load_robot("planar3")
    dyn = ArmDynamics(robot, dt=0.03, substeps=1)
    M = dyn.mass_matrix(torch.tensor([[-1.57, 0.35, 0.03]], dtype=F64))[0]
    D = torch.diag(torch.as_tensor(robot.joint_damping_np))
    explicit = torch.linalg.eigvals(torch.eye(3, dtype=F64) - 0.03 * torch.linalg.solve(M, D)).abs().max()
    implicit = torch.linalg.eigvals(torch.linalg.solve(M + 0.03 * D, M)).abs().max()
    assert explicit > 1.0 and implicit < 1.0


def test_torque_clipped_at_limit():
    robot = load_robot("planar3")
    dyn = ArmDynamics(robot, dt=0.03, substeps=30)
    q = torch.tensor([[-1.0, 0.3, 0.2]], dtype=F64)
    qd = torch.zeros_like(q)
    lim = torch.as_tensor(robot.torque_limit_np)
    over = dyn.step(q, qd, torch.stack([10 * lim, -10 * lim]).to(F64)[:1])
    at = dyn.step(q, qd, lim[None].to(F64))
    torch.testing.assert_close(over, at, rtol=0, atol=0)


def test_joint_limit_is_an_inelastic_stop():
    robot = load_robot("planar3")
    dyn = ArmDynamics(robot, dt=0.03, substeps=30)
    hi = float(robot.joint_upper[0])
    q = torch.tensor([[hi - 0.01, 0.3, 0.2], [0.0, 0.3, 0.2]], dtype=F64)
    qd = torch.tensor([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype=F64)
    q1, qd1 = dyn.step(q, qd, torch.tensor([[3.0, 0, 0], [0, 0, 0]], dtype=F64))
    assert q1[0, 0].item() == hi and qd1[0, 0].item() == 0.0
    free = ArmDynamics(robot, dt=0.03, substeps=30, joint_limits=False)
    assert free.step(q, qd, torch.tensor([[3.0, 0, 0], [0, 0, 0]], dtype=F64))[0][0, 0] > hi
    # pushing away from the limit leaves it
    q2, qd2 = dyn.step(q1, qd1, torch.tensor([[-3.0, 0, 0], [0, 0, 0]], dtype=F64))
    assert q2[0, 0] < hi and qd2[0, 0] < 0


def test_rollout_tensor_callback_and_steps_agree():
    robot = load_robot("arm7")
    dyn = ArmDynamics(robot, dt=0.03, substeps=10)
    B, T, n = 3, 5, robot.n_joints
    g = torch.Generator().manual_seed(0)
    q0 = 0.3 * torch.randn(B, n, generator=g, dtype=F64)
    qd0 = 0.3 * torch.randn(B, n, generator=g, dtype=F64)
    tau = torch.randn(B, T, n, generator=g, dtype=F64)
    q, qd = dyn.rollout(q0, qd0, tau)
    assert q.shape == (B, T + 1, n) and qd.shape == (B, T + 1, n)
    qc, qdc = dyn.rollout(q0, qd0, lambda t, qt, qdt: tau[:, t], horizon=T)
    torch.testing.assert_close(qc, q, rtol=0, atol=1e-13)
    torch.testing.assert_close(qdc, qd, rtol=0, atol=1e-12)
    qs, qds = q0, qd0
    for t in range(T):
        qs, qds = dyn.step(qs, qds, tau[:, t])
    torch.testing.assert_close(qs, q[:, -1], rtol=0, atol=1e-13)
    torch.testing.assert_close(qds, qd[:, -1], rtol=0, atol=1e-12)


def test_pd_callback_converges_planar3():
    robot = load_robot("planar3")
    dyn = ArmDynamics(robot, dt=0.03, substeps=30)
    q0 = torch.tensor([[-1.5708, 0.349, 0.035]], dtype=F64)
    target = torch.tensor([[-0.5, 0.8, 0.4]], dtype=F64)
    q, _ = dyn.rollout(q0, torch.zeros_like(q0), lambda t, qt, qdt: 8.0 * (target - qt) - 0.5 * qdt, horizon=150)
    assert (q[0, -1] - target[0]).abs().max() < 1e-2
