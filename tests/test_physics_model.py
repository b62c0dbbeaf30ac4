"""Mass matrix, bias forces, energy and kinematics of `physics.ArmDynamics` against independent references.

References: the closed-form planar 2-link mass matrix and bias; pytorch-kinematics forward
kinematics (the URDF path of `robots`) with COM Jacobians by torch autograd; finite differences
of the Warp mass matrix and potential energy (Lagrange's equations) for the bias forces.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from dgps.dynamics.central_differences import central_jacobian
from physics import ArmDynamics
from robots import load_robot
from robots.robot import Robot

F64 = torch.float64


def planar_chain(masses, lengths, coms, izz, damping=0.0, gravity=(0.0, -9.81, 0.0)) -> Robot:
    """Hand-built planar chain in the x-y plane (joint axes z, links along x); gravity in-plane."""
    n = len(masses)
    origins = np.stack([np.eye(4) for _ in range(n)])
    for i in range(1, n):
        origins[i, 0, 3] = lengths[i - 1]
    ee = np.eye(4)
    ee[0, 3] = lengths[-1]
    return Robot(
        name="hand_planar",
        urdf_path=Path("none"),
        base_link="base",
        ee_link="ee",
        joint_names=tuple(f"j{i}" for i in range(n)),
        body_names=tuple(f"l{i}" for i in range(n)),
        joint_origin=origins,
        joint_axis=np.tile([0.0, 0.0, 1.0], (n, 1)),
        body_mass=np.asarray(masses, float),
        body_com=np.array([[c, 0.0, 0.0] for c in coms]),
        body_inertia=np.stack([np.diag([0.5 * i, 0.7 * i, i]) for i in izz]),
        ee_offset=ee,
        joint_lower=np.full(n, -np.inf),
        joint_upper=np.full(n, np.inf),
        velocity_limit=np.full(n, 10.0),
        torque_limit_np=np.full(n, 100.0),
        joint_damping_np=np.full(n, float(damping)),
        gravity=np.asarray(gravity, float),
    )


# 2-link parameters; a third massless, inertia-free body keeps the chain at n = 3 (shares kernels)
M1, M2, L1, LC1, LC2, I1, I2, G = 1.3, 0.7, 0.5, 0.2, 0.3, 0.02, 0.01, 9.81


@pytest.fixture(scope="module")
def two_link():
    robot = planar_chain([M1, M2, 0.0], [L1, 0.4, 0.1], [LC1, LC2, 0.0], [I1, I2, 0.0])
    return ArmDynamics(robot, dt=0.03, substeps=30)


@pytest.fixture(scope="module", params=["planar3", "arm7"])
def robot_dyn(request):
    robot = load_robot(request.param)
    return robot, ArmDynamics(robot, dt=0.03, substeps=30)


def random_q(robot, B, seed=0):
    g = torch.Generator().manual_seed(seed)
    lo = torch.as_tensor(np.maximum(robot.joint_lower, -3.0))
    hi = torch.as_tensor(np.minimum(robot.joint_upper, 3.0))
    return lo + (hi - lo) * torch.rand(B, robot.n_joints, generator=g, dtype=F64)


def test_two_link_mass_matrix_closed_form(two_link):
    q = torch.tensor([[0.3, 0.7, 0.0], [1.0, -2.4, 1.0], [-2.0, 3.1, 0.2]], dtype=F64)
    M = two_link.mass_matrix(q)
    c2 = torch.cos(q[:, 1])
    m11 = I1 + I2 + M1 * LC1**2 + M2 * (L1**2 + LC2**2 + 2 * L1 * LC2 * c2)
    m12 = I2 + M2 * (LC2**2 + L1 * LC2 * c2)
    m22 = torch.full_like(c2, I2 + M2 * LC2**2)
    ref = torch.stack([torch.stack([m11, m12], -1), torch.stack([m12, m22], -1)], -2)
    torch.testing.assert_close(M[:, :2, :2], ref, rtol=1e-12, atol=1e-14)
    assert torch.all(M[:, 2, :] == 0) and torch.all(M[:, :, 2] == 0)


def test_two_link_bias_closed_form(two_link):
    """Coriolis/centrifugal and in-plane gravity torques of the textbook 2-link arm."""
    q = torch.tensor([[0.3, 0.7, 0.0], [1.0, -2.4, 0.5]], dtype=F64)
    qd = torch.tensor([[0.5, -1.0, 0.3], [2.0, 0.3, -1.0]], dtype=F64)
    b = two_link.bias(q, qd)
    h = -M2 * L1 * LC2 * torch.sin(q[:, 1])
    q1, q12 = q[:, 0], q[:, 0] + q[:, 1]
    g1 = (M1 * LC1 + M2 * L1) * G * torch.cos(q1) + M2 * LC2 * G * torch.cos(q12)
    g2 = M2 * LC2 * G * torch.cos(q12)
    b1 = h * qd[:, 1] ** 2 + 2 * h * qd[:, 0] * qd[:, 1] + g1
    b2 = -h * qd[:, 0] ** 2 + g2
    torch.testing.assert_close(b[:, :2], torch.stack([b1, b2], -1), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(b[:, 2], torch.zeros_like(b1), rtol=0, atol=1e-14)


def test_mass_matrix_symmetric_positive_definite(robot_dyn):
    robot, dyn = robot_dyn
    M = dyn.mass_matrix(random_q(robot, 64, seed=1))
    torch.testing.assert_close(M, M.transpose(1, 2), rtol=0, atol=1e-14)
    assert torch.linalg.eigvalsh(M).min() > 0


def _pk_mass_matrix(robot, q):
    """M = sum_i m_i Jv_i^T Jv_i + Jw_i^T (R_i I_i R_i^T) Jw_i with body poses from pytorch-kinematics
    and the COM Jacobians by autograd (Jw from dR/dq_j R^T)."""
    n = robot.n_joints
    com = torch.as_tensor(robot.body_com, dtype=F64)
    inertia = torch.as_tensor(robot.body_inertia, dtype=F64)
    mass = torch.as_tensor(robot.body_mass, dtype=F64)

    def body_poses(qq):
        return robot.link_poses(qq[None])[0, 1 : n + 1]  # [n, 4, 4]

    T = body_poses(q)
    dT = torch.autograd.functional.jacobian(body_poses, q)  # [n, 4, 4, n_q]
    M = torch.zeros(n, n, dtype=F64)
    for i in range(n):
        R = T[i, :3, :3]
        Jv = dT[i, :3, :3].permute(2, 0, 1) @ com[i] + dT[i, :3, 3].permute(1, 0)  # [n_q, 3]
        W = dT[i, :3, :3].permute(2, 0, 1) @ R.T  # [n_q, 3, 3] skew(omega_j)
        Jw = torch.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1)  # [n_q, 3]
        Iw = R @ inertia[i] @ R.T
        M += mass[i] * Jv @ Jv.T + Jw @ Iw @ Jw.T
    return M


def test_mass_matrix_against_pytorch_kinematics(robot_dyn):
    robot, dyn = robot_dyn
    q = random_q(robot, 4, seed=2)
    M = dyn.mass_matrix(q)
    ref = torch.stack([_pk_mass_matrix(robot, qi) for qi in q])
    torch.testing.assert_close(M, ref, rtol=1e-10, atol=1e-12)


def _planar3_hand_mass_matrix(q, l1, l2, m, a, izz):
    """Planar 3R mass matrix by hand: COM Jacobians of c1 = a1 e(q1), c2 = l1 e(q1) + a2 e(q12),
    c3 = l1 e(q1) + l2 e(q12) + a3 e(q123) with e(t) = (cos t, sin t); angular rows 1, 11, 111."""
    s1, s12, s123 = q[0], q[0] + q[1], q[0] + q[1] + q[2]

    def d(t):  # derivative of e(t)
        return np.array([-np.sin(t), np.cos(t)])

    J1 = np.stack([a[0] * d(s1), 0 * d(s1), 0 * d(s1)], 1)
    J2 = np.stack([l1 * d(s1) + a[1] * d(s12), a[1] * d(s12), 0 * d(s1)], 1)
    J3 = np.stack([l1 * d(s1) + l2 * d(s12) + a[2] * d(s123), l2 * d(s12) + a[2] * d(s123), a[2] * d(s123)], 1)
    w = [np.array([1.0, 0, 0]), np.array([1.0, 1, 0]), np.array([1.0, 1, 1])]
    return sum(m[i] * J.T @ J + izz[i] * np.outer(w[i], w[i]) for i, J in enumerate((J1, J2, J3)))


def test_planar3_mass_matrix_hand_computed():
    """planar3 against the paper's geometry (docs/design.md section 4.1): solid cylinders
    r = 0.025 m, masses 1.272, 0.848 kg, lengths 0.30, 0.20 m starting 0.0 / 0.035 m after their
    joints; joint spacing 0.335, 0.27 m. The distal body (0.424 kg cylinder + 0.1 kg gripper) is
    taken from the Robot after checking its mass and COM against the same geometry."""
    robot = load_robot("planar3")
    dyn = ArmDynamics(robot, dt=0.03, substeps=30)
    r = 0.025

    def cyl_izz(mass, length):
        return mass * (3 * r**2 + length**2) / 12

    m3 = 0.424 + 0.1
    a3 = (0.424 * (0.035 + 0.05) + 0.1 * 0.195) / m3
    assert abs(robot.body_mass[2] - m3) < 1e-9 and abs(robot.body_com[2, 0] - a3) < 1e-6
    m = [1.272, 0.848, m3]
    a = [0.15, 0.035 + 0.10, a3]
    izz = [cyl_izz(1.272, 0.30), cyl_izz(0.848, 0.20), robot.body_inertia[2, 2, 2]]
    q = random_q(robot, 5, seed=10)
    M = dyn.mass_matrix(q)
    ref = torch.stack([torch.as_tensor(_planar3_hand_mass_matrix(qi.numpy(), 0.335, 0.27, m, a, izz)) for qi in q])
    torch.testing.assert_close(M, ref, rtol=1e-9, atol=1e-12)


def test_bias_from_lagrange_equations(robot_dyn):
    """b_i = sum_jk (dM_ij/dq_k - 0.5 dM_jk/dq_i) qd_j qd_k + dV/dq_i, the derivatives by central
    differences of the Warp mass matrix and energy (float64, h = 1e-6)."""
    robot, dyn = robot_dyn
    n = robot.n_joints
    q = random_q(robot, 3, seed=3)
    qd = torch.randn(3, n, generator=torch.Generator().manual_seed(4), dtype=F64)
    eps = 1e-6
    zero = torch.zeros_like(q)
    dM = central_jacobian(dyn.mass_matrix, q, eps)  # [B, i, j, k] = dM_ij / dq_k
    dV = central_jacobian(lambda qv: dyn.energy(qv, zero), q, eps)
    cor = torch.einsum("bijk,bj,bk->bi", dM, qd, qd) - 0.5 * torch.einsum("bjki,bj,bk->bi", dM, qd, qd)
    torch.testing.assert_close(dyn.bias(q, qd), cor + dV, rtol=1e-6, atol=1e-7)


def test_gravity_acts_on_arm7_not_on_planar3():
    for name, expect_gravity in (("planar3", False), ("arm7", True)):
        robot = load_robot(name)
        dyn = ArmDynamics(robot, dt=0.03, substeps=30)
        q = random_q(robot, 8, seed=5)
        g = dyn.bias(q, torch.zeros_like(q))
        q1, qd1 = dyn.step(q, torch.zeros_like(q), torch.zeros_like(q))
        if expect_gravity:
            assert g.abs().max() > 1.0 and qd1.abs().max() > 1e-2
        else:
            assert g.abs().max() < 1e-12 and qd1.abs().max() < 1e-12
            torch.testing.assert_close(q1, q, rtol=0, atol=1e-14)


def test_ee_pose_matches_pytorch_kinematics(robot_dyn):
    robot, dyn = robot_dyn
    q = random_q(robot, 16, seed=6)
    torch.testing.assert_close(dyn.ee_pose(q), robot.fk(q), rtol=0, atol=1e-12)


def test_float32_matches_float64(robot_dyn):
    robot, dyn = robot_dyn
    dyn32 = ArmDynamics(robot, dt=0.03, substeps=30, dtype=torch.float32)
    q = random_q(robot, 8, seed=7)
    qd = 0.5 * torch.randn(8, robot.n_joints, generator=torch.Generator().manual_seed(8), dtype=F64)
    tau = 0.3 * torch.as_tensor(robot.torque_limit_np) * torch.randn(
        8, robot.n_joints, generator=torch.Generator().manual_seed(9), dtype=F64
    )
    q64, qd64 = dyn.step(q, qd, tau)
    q32, qd32 = dyn32.step(q.float(), qd.float(), tau.float())
    assert q32.dtype == torch.float32
    torch.testing.assert_close(q32.double(), q64, rtol=0, atol=1e-4)
    torch.testing.assert_close(qd32.double(), qd64, rtol=0, atol=5e-3 * max(1.0, qd64.abs().max().item()))
    torch.testing.assert_close(dyn32.mass_matrix(q.float()).double(), dyn.mass_matrix(q), rtol=1e-5, atol=1e-6)
