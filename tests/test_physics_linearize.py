"""`ArmDynamics.linearize` (Warp autodiff over all substeps) against central finite differences of
`step` in float64, plus batch-size/order independence and the clipped-torque convention."""
from __future__ import annotations

import pytest
import torch

from physics import ArmDynamics
from physics.testing import interior_states
from robots import load_robot

F64 = torch.float64


@pytest.fixture(scope="module", params=["planar3", "arm7"])
def setup(request):
    robot = load_robot(request.param)
    dyn = ArmDynamics(robot, dt=0.03, substeps=30)
    return robot, dyn




def fd_jacobians(dyn, q, qd, tau, eps=1e-6):
    n = q.shape[1]
    x = torch.cat([q, qd], 1)

    def f(x, u):
        return torch.cat(dyn.step(x[:, :n].contiguous(), x[:, n:].contiguous(), u), 1)

    eye = torch.eye(2 * n, dtype=F64)
    A = torch.stack([(f(x + eps * eye[i], tau) - f(x - eps * eye[i], tau)) / (2 * eps) for i in range(2 * n)], 2)
    eu = torch.eye(n, dtype=F64)
    B = torch.stack([(f(x, tau + eps * eu[i]) - f(x, tau - eps * eu[i])) / (2 * eps) for i in range(n)], 2)
    return A, B


def rel_err(X, ref):
    """Per batch element: max |X - ref| / max |ref|."""
    return ((X - ref).flatten(1).abs().max(1).values / ref.flatten(1).abs().max(1).values).max().item()


def test_linearize_matches_central_differences(setup):
    robot, dyn = setup
    q, qd, tau = interior_states(robot, 4, seed=0)
    q1, _ = dyn.step(q, qd, tau)
    lo, hi = torch.as_tensor(robot.joint_lower), torch.as_tensor(robot.joint_upper)
    assert torch.all((q1 > lo + 0.05) & (q1 < hi - 0.05))  # the FD stencil never touches a stop
    A, B, q_lin, qd_lin = dyn.linearize(q, qd, tau, return_step=True)
    torch.testing.assert_close(q_lin, q1, rtol=0, atol=1e-14)
    n = robot.n_joints
    assert A.shape == (4, 2 * n, 2 * n) and B.shape == (4, 2 * n, n)
    A_fd, B_fd = fd_jacobians(dyn, q, qd, tau)
    assert rel_err(A, A_fd) < 1e-6
    assert rel_err(B, B_fd) < 1e-6
    # a wrong Jacobian is far off: the identity-plus-dt guess differs at the 1e-2 level
    assert rel_err(torch.eye(2 * n, dtype=F64).expand_as(A), A_fd) > 1e-3


def test_linearize_independent_of_batch_size_and_order(setup):
    robot, dyn = setup
    q, qd, tau = interior_states(robot, 5, seed=1)
    A, B = dyn.linearize(q, qd, tau)
    perm = torch.tensor([3, 0, 4, 2, 1])
    Ap, Bp = dyn.linearize(q[perm], qd[perm], tau[perm])
    torch.testing.assert_close(Ap, A[perm], rtol=0, atol=1e-13)
    torch.testing.assert_close(Bp, B[perm], rtol=0, atol=1e-13)
    A1, B1 = dyn.linearize(q[2:3], qd[2:3], tau[2:3])
    torch.testing.assert_close(A1, A[2:3], rtol=0, atol=1e-13)
    torch.testing.assert_close(B1, B[2:3], rtol=0, atol=1e-13)
    # repeated call on a reused workspace: no gradient accumulation between calls
    A2, B2 = dyn.linearize(q, qd, tau)
    torch.testing.assert_close(A2, A, rtol=0, atol=0)
    torch.testing.assert_close(B2, B, rtol=0, atol=0)


def test_clipped_torque_has_zero_jacobian():
    robot = load_robot("planar3")
    dyn = ArmDynamics(robot, dt=0.03, substeps=30)
    q, qd, tau = interior_states(robot, 2, seed=2)
    tau[:, 1] = 5.0 * float(robot.torque_limit_np[1])  # saturated
    _, B = dyn.linearize(q, qd, tau)
    assert torch.all(B[:, :, 1] == 0)
    assert B[:, :, 0].abs().max() > 1e-3 and B[:, :, 2].abs().max() > 1e-3


def test_linearize_float32_close_to_float64():
    robot = load_robot("planar3")
    q, qd, tau = interior_states(robot, 3, seed=3)
    A64, B64 = ArmDynamics(robot, dt=0.03, substeps=30).linearize(q, qd, tau)
    A32, B32 = ArmDynamics(robot, dt=0.03, substeps=30, dtype=torch.float32).linearize(q.float(), qd.float(), tau.float())
    assert A32.dtype == torch.float32
    assert rel_err(A32.double(), A64) < 1e-3 and rel_err(B32.double(), B64) < 1e-3
