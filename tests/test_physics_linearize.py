"""`ArmDynamics.linearize` against central finite differences of `step` in float64, plus
batch-size/order independence and the clipped-torque convention, for both methods; and the
forward-mode tangents (the default) against the tape's reverse mode (the reference) to 1e-9,
on joint stops and clipped torques included."""
from __future__ import annotations

import pytest
import torch

from dgps.dynamics.central_differences import step_jacobians
from physics import ArmDynamics
from tests.physics_problems import interior_states
from robots import load_robot

F64 = torch.float64


# arm7's forward-mode module takes about 4 minutes to compile on a 2-core CPU with a cold Warp
# cache (planar3's 13 s): its tests run in `make test-slow`
ARM7_SLOW = pytest.param("arm7", marks=pytest.mark.slow)


@pytest.fixture(scope="module", params=["planar3", ARM7_SLOW])
def setup(request):
    robot = load_robot(request.param)
    dyn = ArmDynamics(robot, dt=0.03, substeps=30)
    return robot, dyn


METHODS = ["forward", "tape"]


def fd_jacobians(dyn, q, qd, tau, eps=1e-6):
    return step_jacobians(dyn.step, q, qd, tau, eps)


def rel_err(X, ref):
    """Per batch element: max |X - ref| / max |ref|."""
    return ((X - ref).flatten(1).abs().max(1).values / ref.flatten(1).abs().max(1).values).max().item()


@pytest.mark.parametrize("method", METHODS)
def test_linearize_matches_central_differences(setup, method):
    robot, dyn = setup
    q, qd, tau = interior_states(robot, 4, seed=0)
    q1, _ = dyn.step(q, qd, tau)
    lo, hi = torch.as_tensor(robot.joint_lower), torch.as_tensor(robot.joint_upper)
    assert torch.all((q1 > lo + 0.05) & (q1 < hi - 0.05))  # the FD stencil never touches a stop
    A, B, q_lin, qd_lin = dyn.linearize(q, qd, tau, return_step=True, method=method)
    torch.testing.assert_close(q_lin, q1, rtol=0, atol=1e-14)
    n = robot.n_joints
    assert A.shape == (4, 2 * n, 2 * n) and B.shape == (4, 2 * n, n)
    A_fd, B_fd = fd_jacobians(dyn, q, qd, tau)
    assert rel_err(A, A_fd) < 1e-6
    assert rel_err(B, B_fd) < 1e-6
    # a wrong Jacobian is far off: the identity-plus-dt guess differs at the 1e-2 level
    assert rel_err(torch.eye(2 * n, dtype=F64).expand_as(A), A_fd) > 1e-3


@pytest.mark.parametrize("method", METHODS)
def test_linearize_independent_of_batch_size_and_order(setup, method):
    robot, dyn = setup
    q, qd, tau = interior_states(robot, 5, seed=1)
    A, B = dyn.linearize(q, qd, tau, method=method)
    perm = torch.tensor([3, 0, 4, 2, 1])
    Ap, Bp = dyn.linearize(q[perm], qd[perm], tau[perm], method=method)
    torch.testing.assert_close(Ap, A[perm], rtol=0, atol=1e-13)
    torch.testing.assert_close(Bp, B[perm], rtol=0, atol=1e-13)
    A1, B1 = dyn.linearize(q[2:3], qd[2:3], tau[2:3], method=method)
    torch.testing.assert_close(A1, A[2:3], rtol=0, atol=1e-13)
    torch.testing.assert_close(B1, B[2:3], rtol=0, atol=1e-13)
    # repeated call on a reused workspace: no gradient accumulation between calls
    A2, B2 = dyn.linearize(q, qd, tau, method=method)
    torch.testing.assert_close(A2, A, rtol=0, atol=0)
    torch.testing.assert_close(B2, B, rtol=0, atol=0)


@pytest.mark.parametrize("method", METHODS)
def test_clipped_torque_has_zero_jacobian(method):
    robot = load_robot("planar3")
    dyn = ArmDynamics(robot, dt=0.03, substeps=30)
    q, qd, tau = interior_states(robot, 2, seed=2)
    tau[:, 1] = 5.0 * float(robot.torque_limit_np[1])  # saturated
    _, B = dyn.linearize(q, qd, tau, method=method)
    assert torch.all(B[:, :, 1] == 0)
    assert B[:, :, 0].abs().max() > 1e-3 and B[:, :, 2].abs().max() > 1e-3


@pytest.mark.parametrize("method", METHODS)
def test_linearize_float32_close_to_float64(method):
    robot = load_robot("planar3")
    q, qd, tau = interior_states(robot, 3, seed=3)
    A64, B64 = ArmDynamics(robot, dt=0.03, substeps=30).linearize(q, qd, tau, method=method)
    A32, B32 = ArmDynamics(robot, dt=0.03, substeps=30, dtype=torch.float32).linearize(
        q.float(), qd.float(), tau.float(), method=method)
    assert A32.dtype == torch.float32
    assert rel_err(A32.double(), A64) < 1e-3 and rel_err(B32.double(), B64) < 1e-3


def edge_states(robot, seed=4):
    """Interior states plus, per joint, the cases where the step's kinks act: on a stop with the
    velocity into it (held there), on a stop moving away, crossing into a stop during the step,
    exactly on a stop at rest, and torques clipped, on the clip boundary and just inside it."""
    n = robot.n_joints
    q, qd, tau = interior_states(robot, 6 * n + 8, seed=seed, torque_fraction=0.9)
    lo, hi = torch.as_tensor(robot.joint_lower), torch.as_tensor(robot.joint_upper)
    lim = torch.as_tensor(robot.torque_limit_np)
    g = torch.Generator().manual_seed(seed + 1)
    for j in range(n):
        r = 6 * j
        q[r, j], qd[r, j] = hi[j], 1.5  # on the upper stop, pushing into it
        q[r + 1, j], qd[r + 1, j] = lo[j], -1.5  # on the lower stop, pushing into it
        q[r + 2, j], qd[r + 2, j] = hi[j], -2.0  # on the stop, leaving it
        q[r + 3, j], qd[r + 3, j] = hi[j] - 0.01, 2.0  # reaches the stop within the step
        q[r + 4, j], qd[r + 4, j] = lo[j], 0.0  # on the stop at rest
        tau[r + 4, j] = -lim[j]  # ... pushed into it at the clip boundary
        tau[r + 5, j] = (3.0 if j % 2 else -3.0) * lim[j]  # clipped
    b = 6 * n
    tau[b] = lim  # every torque on its upper clip boundary (Warp's clamp: zero derivative there)
    tau[b + 1] = -lim  # ... on the lower one (derivative one there)
    tau[b + 2] = 2.0 * lim * torch.sign(torch.randn(n, generator=g, dtype=F64))  # all clipped
    tau[b + 3] = lim * (1 - 1e-9)  # just inside
    q[b + 4], qd[b + 4] = hi, torch.full((n,), 1.0, dtype=F64)  # every joint on its upper stop
    q[b + 5], qd[b + 5] = lo, torch.full((n,), -1.0, dtype=F64)
    qd[b + 6] = 3.0 * torch.randn(n, generator=g, dtype=F64)  # fast
    tau[b + 7] = 0.0
    return q, qd, tau


@pytest.mark.parametrize("name", ["planar3", ARM7_SLOW])
def test_forward_tangents_equal_the_tape_on_stops_and_clipped_torques(name):
    robot = load_robot(name)
    dyn = ArmDynamics(robot, dt=0.03, substeps=30)
    q, qd, tau = edge_states(robot)
    A, B, qn, qdn = dyn.linearize(q, qd, tau, return_step=True, method="forward")
    A_t, B_t, qn_t, qdn_t = dyn.linearize(q, qd, tau, return_step=True, method="tape")
    q1, qd1 = dyn.step(q, qd, tau)
    torch.testing.assert_close(qn, q1, rtol=0, atol=1e-14)
    torch.testing.assert_close(qdn, qd1, rtol=0, atol=1e-14)
    J, J_t = torch.cat([A, B], 2), torch.cat([A_t, B_t], 2)
    assert rel_err(J, J_t) < 1e-9
    # the kinks are exercised: joints end held on a stop (zero rows), clipped torques give zero columns
    n = robot.n_joints
    on_stop = (qn == torch.as_tensor(robot.joint_upper)) | (qn == torch.as_tensor(robot.joint_lower))
    assert on_stop.sum() >= n
    assert torch.all(J[:, :n][on_stop] == 0) and torch.all(J_t[:, :n][on_stop] == 0)
    for j in range(n):
        assert torch.all(B[6 * j + 5, :, j] == 0)
    assert torch.all(B[6 * n + 2] == 0)


@pytest.mark.parametrize("name", ["planar3", ARM7_SLOW])
def test_forward_tangents_equal_the_tape_without_joint_limits_and_in_float32(name):
    robot = load_robot(name)
    q, qd, tau = edge_states(robot, seed=7)
    dyn = ArmDynamics(robot, dt=0.03, substeps=30, joint_limits=False)
    J = torch.cat(dyn.linearize(q, qd, tau, method="forward"), 2)
    J_t = torch.cat(dyn.linearize(q, qd, tau, method="tape"), 2)
    assert rel_err(J, J_t) < 1e-9
    dyn32 = ArmDynamics(robot, dt=0.03, substeps=30, dtype=torch.float32)
    q, qd, tau = interior_states(robot, 8, seed=8)
    J32 = torch.cat(dyn32.linearize(q.float(), qd.float(), tau.float(), method="forward"), 2)
    J32_t = torch.cat(dyn32.linearize(q.float(), qd.float(), tau.float(), method="tape"), 2)
    assert J32.dtype == torch.float32 and rel_err(J32.double(), J32_t.double()) < 1e-4


def test_linearize_rejects_an_unknown_method(setup):
    robot, dyn = setup
    q, qd, tau = interior_states(robot, 1, seed=0)
    with pytest.raises(ValueError, match="method must be"):
        dyn.linearize(q, qd, tau, method="fd")
