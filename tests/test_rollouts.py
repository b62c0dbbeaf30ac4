"""Closed-loop rollouts: `physics.ArmDynamics.closed_loop` and `dgps.task.rollouts.simulate` (the loop's
fast path) against the step-by-step references (`ArmDynamics.rollout` with a callback, and
`dgps.task.rollouts.rollout` over `ArmDynamics.step` and `ReachingTask.state`)."""
import math

import pytest
import torch

from dgps.policy.network import GlobalPolicy
from dgps.task.rollouts import rollout, simulate
from dgps.task.sampling import linear_gaussian_action
from dgps.config import compose
from dgps.task.reaching import ReachingTask
from physics import ArmDynamics
from robots import load_robot

F64 = torch.float64


def _start(n, B, seed):
    g = torch.Generator().manual_seed(seed)
    return 0.4 * torch.randn(B, n, generator=g, dtype=F64), 0.2 * torch.randn(B, n, generator=g, dtype=F64)


@pytest.mark.parametrize("name", ["planar3", "arm7"])
def test_closed_loop_equals_stepping_and_poses_equal_fk(name):
    sim = ArmDynamics(load_robot(name))
    n, B, T = sim.n, 5, 12
    q0, qd0 = _start(n, B, 0)
    K = torch.randn(T, B, n, n, generator=torch.Generator().manual_seed(1), dtype=F64)
    ctrl = lambda t, q, qd: (K[t] @ q.unsqueeze(-1)).squeeze(-1) - 2.0 * qd  # noqa: E731
    out = sim.closed_loop(q0, qd0, T, lambda t, q, qd, pose: ctrl(t, q, qd))
    # reference: one validated `step` per control step
    qs, qds, q, qd = [q0], [qd0], q0, qd0
    for t in range(T):
        q, qd = sim.step(q, qd, ctrl(t, q, qd))
        qs.append(q)
        qds.append(qd)
    q_ref, qd_ref = torch.stack(qs, 1), torch.stack(qds, 1)
    assert torch.equal(out["q"], q_ref) and torch.equal(out["qd"], qd_ref)
    q_cb, qd_cb = sim.rollout(q0, qd0, ctrl, horizon=T)  # the validated callback rollout
    assert torch.equal(q_cb, q_ref) and torch.equal(qd_cb, qd_ref)
    assert torch.equal(out["tau"], sim.last_torques)
    assert torch.equal(out["pose"], sim.ee_pose(q_ref.reshape(-1, n)).reshape(B, T + 1, 4, 4))
    assert out["fail_step"].tolist() == [-1] * B


def test_closed_loop_flags_nonfinite_torque_and_state_per_element():
    sim = ArmDynamics(load_robot("planar3"))
    q0, qd0 = _start(3, 4, 2)

    def ctrl(t, q, qd, pose):
        tau = -q - qd
        if t == 3:
            tau[1, 0] = math.nan  # a bad torque
        if t == 5:
            tau[2, 2] = math.inf
        return tau

    ref = sim.closed_loop(q0, qd0, 8, lambda t, q, qd, pose: -q - qd)
    out = sim.closed_loop(q0, qd0, 8, ctrl)
    assert out["fail_step"].tolist() == [-1, 3, 5, -1]
    assert sim.last_nonfinite.tolist() == [False, True, True, False]
    for b, f in ((1, 3), (2, 5)):
        assert torch.equal(out["q"][b, : f + 1], ref["q"][b, : f + 1])  # untouched up to the failure
        assert not out["q"][b, f + 1:].any() and not out["qd"][b, f + 1:].any()  # then held at zero
    keep = [0, 3]
    assert torch.equal(out["q"][keep], ref["q"][keep]) and torch.equal(out["qd"][keep], ref["qd"][keep])
    for k in ("q", "qd", "pose"):
        assert torch.isfinite(out[k]).all()


def test_closed_loop_rejects_bad_controller_output_and_horizon():
    sim = ArmDynamics(load_robot("planar3"))
    q0, qd0 = _start(3, 2, 3)
    with pytest.raises(ValueError, match=r"controller output must be a tensor \[B, n\] = \[2, 3\]"):
        sim.closed_loop(q0, qd0, 3, lambda t, q, qd, pose: q[:, :2])
    with pytest.raises(ValueError, match="horizon"):
        sim.closed_loop(q0, qd0, 0, lambda t, q, qd, pose: q)


@pytest.mark.parametrize("name", ["planar3", "arm7"])
@pytest.mark.parametrize("controller", ["linear_gaussian", "network"])
def test_simulate_equals_reference_rollout(name, controller):
    sim = ArmDynamics(load_robot(name))
    task = ReachingTask.from_config(compose([f"task={name}"]).task, sim.robot).with_fk(sim.ee_pose, "cpu")
    n, B, T = sim.n, 6, 15
    cond = torch.arange(B) % len(task.conditions)
    tgt, obs = task.condition_frames(cond, F64, "cpu")
    q0, qd0 = _start(n, B, 4)
    g = torch.Generator().manual_seed(5)
    if controller == "linear_gaussian":
        act = linear_gaussian_action(0.1 * torch.randn(B, T, n, task.dX, generator=g, dtype=F64),
                                     torch.randn(B, T, n, generator=g, dtype=F64),
                                     0.3 * torch.eye(n, dtype=F64).expand(B, T, n, n),
                                     torch.randn(B, T, n, generator=g, dtype=F64))
    else:
        net = GlobalPolicy(task.dX, n)
        act = lambda t, x: net(x).to(F64).detach()  # noqa: E731
    ref = rollout(sim.step, lambda q, qd: task.state(q, qd, target=tgt, obstacle=obs), q0, qd0, T, act)
    got = simulate(sim, lambda q, qd, pose: task.state_from_pose(q, qd, pose, target=tgt, obstacle=obs),
                   q0, qd0, T, act)
    for k in ("x", "u", "q", "qd"):
        assert torch.allclose(getattr(got, k), getattr(ref, k), rtol=1e-12, atol=1e-12), k
    assert got.finite.all() and got.fail_step.tolist() == [-1] * B


def test_simulate_flags_a_nonfinite_action_and_zeroes_the_rest_of_its_rows():
    sim = ArmDynamics(load_robot("planar3"))
    q0, qd0 = _start(3, 3, 6)
    feats = lambda q, qd, pose: torch.cat([q, qd], -1)  # noqa: E731

    def act(t, x):
        u = -x[:, :3]
        if t == 4:
            u = u.clone()
            u[2, 1] = math.nan
        return u

    ro = simulate(sim, feats, q0, qd0, 9, act)
    ref = simulate(sim, feats, q0, qd0, 9, lambda t, x: -x[:, :3])
    assert ro.finite.tolist() == [True, True, False] and ro.fail_step.tolist() == [-1, -1, 4]
    assert ro.failures() == [(2, 4, "non-finite state or action")]
    assert torch.equal(ro.x[:2], ref.x[:2]) and torch.equal(ro.q[:2], ref.q[:2])
    assert torch.equal(ro.x[2, :4], ref.x[2, :4]) and not ro.x[2, 4:].any() and not ro.u[2, 4:].any()
    assert not ro.q[2, 5:].any()
    assert all(torch.isfinite(getattr(ro, k)).all() for k in ("x", "u", "q", "qd"))
