"""`robots`: URDF loading, folding of fixed joints, inertias, errors, FK and Jacobians.

References are independent of the loader: the closed-form planar FK, a hand-written product of
the Robot's joint_origin / axis-angle / ee_offset transforms (own Rodrigues formula), the solid
cylinder inertia formula, the parallel-axis theorem written out per case, and float64 finite
differences of FK for the Jacobian.
"""
from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

from dgps.dynamics.central_differences import central_jacobian
from robots import available_robots, load_robot
from robots.loader import URDF_DIR

F64 = torch.float64


@pytest.fixture(scope="module")
def planar3():
    return load_robot("planar3")


@pytest.fixture(scope="module")
def arm7():
    return load_robot("arm7")


def rodrigues(axis, angle):
    """Own rotation matrix about a unit axis (numpy), independent of robots.transforms."""
    x, y, z = axis
    c, s, C = math.cos(angle), math.sin(angle), 1.0 - math.cos(angle)
    return np.array([
        [c + x * x * C, x * y * C - z * s, x * z * C + y * s],
        [y * x * C + z * s, c + y * y * C, y * z * C - x * s],
        [z * x * C - y * s, z * y * C + x * s, c + z * z * C],
    ])


def product_fk(robot, q):
    """Body frames and EE pose from the Robot's chain parameters: q [n] -> ([n, 4, 4], [4, 4])."""
    T = np.eye(4)
    bodies = []
    for i in range(robot.n_joints):
        Rq = np.eye(4)
        Rq[:3, :3] = rodrigues(robot.joint_axis[i], float(q[i]))
        T = T @ robot.joint_origin[i] @ Rq
        bodies.append(T.copy())
    return np.stack(bodies), T @ robot.ee_offset


def random_q(robot, B, seed=0):
    rng = np.random.default_rng(seed)
    return torch.as_tensor(rng.uniform(robot.joint_lower, robot.joint_upper, (B, robot.n_joints)))


# ---- loading and facts ---------------------------------------------------------------------------

def test_registry_lists_both_robots():
    assert {"planar3", "arm7"} <= set(available_robots())


@pytest.mark.parametrize("name,n", [("planar3", 3), ("arm7", 7)])
def test_robot_loads_with_consistent_shapes(name, n):
    r = load_robot(name)
    assert r.name == name and r.n_joints == n
    assert r.urdf_path == (URDF_DIR / f"{name}.urdf").resolve()
    assert r.joint_origin.shape == (n, 4, 4) and r.joint_axis.shape == (n, 3)
    assert r.body_mass.shape == (n,) and r.body_com.shape == (n, 3) and r.body_inertia.shape == (n, 3, 3)
    np.testing.assert_allclose(np.linalg.norm(r.joint_axis, axis=1), 1.0)
    assert np.all(r.joint_lower < r.joint_upper)
    np.testing.assert_array_equal(r.gravity, [0.0, 0.0, -9.81])
    for t, ref in ((r.torque_limit, r.torque_limit_np), (r.joint_damping, r.joint_damping_np)):
        assert t.dtype == F64 and t.shape == (n,)
        np.testing.assert_array_equal(t.numpy(), ref)
    assert np.all(r.torque_limit_np > 0) and np.all(r.joint_damping_np > 0)


@pytest.mark.parametrize("name", ["planar3", "arm7"])
def test_inertias_physical(name):
    r = load_robot(name)
    assert np.all(r.body_mass > 0)
    for I in r.body_inertia:
        np.testing.assert_allclose(I, I.T, atol=1e-15)
        e = np.linalg.eigvalsh(I)
        assert e[0] > 0
        for a, b, c in ((0, 1, 2), (0, 2, 1), (1, 2, 0)):
            assert e[a] + e[b] >= e[c] * (1 - 1e-9)


def test_planar3_matches_design_section_4(planar3):
    r = planar3
    assert r.total_mass == pytest.approx(1.272 + 0.848 + 0.424 + 0.1, abs=1e-12)
    np.testing.assert_allclose(r.joint_origin[1:, :3, 3], [[0.335, 0, 0], [0.27, 0, 0]], atol=0)
    np.testing.assert_allclose(r.ee_offset[:3, 3], [0.195, 0, 0], atol=0)
    np.testing.assert_allclose(r.joint_axis, np.tile([0, 0, 1.0], (3, 1)))
    np.testing.assert_allclose(r.joint_lower, -2.18)
    np.testing.assert_allclose(r.joint_upper, 2.18)
    np.testing.assert_allclose(r.torque_limit_np, 3.0)
    np.testing.assert_allclose(r.joint_damping_np, 0.7)
    # reach: fully stretched EE at 0.8 m
    T = r.fk(torch.zeros(3, dtype=F64))
    np.testing.assert_allclose(T[:3, 3].numpy(), [0.8, 0, 0], atol=1e-15)
    # bodies 1, 2: solid cylinders (r 0.025) along x, starting 0 / 0.035 m after the joint
    rad = 0.025
    for i, (m, L, start) in enumerate([(1.272, 0.30, 0.0), (0.848, 0.20, 0.035)]):
        assert r.body_mass[i] == pytest.approx(m)
        np.testing.assert_allclose(r.body_com[i], [start + L / 2, 0, 0], atol=1e-15)
        np.testing.assert_allclose(np.diag(r.body_inertia[i]),
                                   [m * rad**2 / 2, m * (3 * rad**2 + L**2) / 12, m * (3 * rad**2 + L**2) / 12],
                                   rtol=1e-12)
    # body 3 = link3 (0.424 kg, COM 0.085) + gripper (0.1 kg sphere r 0.02 at 0.195), parallel axis
    m3, mg, c3, cg = 0.424, 0.1, 0.035 + 0.05, 0.195
    m = m3 + mg
    c = (m3 * c3 + mg * cg) / m
    ig = 0.4 * mg * 0.02**2
    i3_perp = m3 * (3 * rad**2 + 0.1**2) / 12
    expect_perp = i3_perp + m3 * (c3 - c) ** 2 + ig + mg * (cg - c) ** 2
    assert r.body_mass[2] == pytest.approx(m)
    np.testing.assert_allclose(r.body_com[2], [c, 0, 0], atol=1e-15)
    np.testing.assert_allclose(r.body_inertia[2], np.diag([m3 * rad**2 / 2 + ig, expect_perp, expect_perp]),
                               rtol=1e-12, atol=1e-18)


def test_arm7_holds_itself_against_gravity(arm7):
    r = arm7
    # at q = 0 the arm hangs along -z with all frames parallel: world COM depth = lever arm when
    # the shoulder pitch (or roll) turns the stretched arm horizontal
    bodies, _ = product_fk(r, np.zeros(7))
    com_z = np.array([(B[:3, :3] @ c + B[:3, 3])[2] for B, c in zip(bodies, r.body_com)])
    hold_shoulder = 9.81 * float(np.sum(r.body_mass * -com_z))
    hold_elbow = 9.81 * float(np.sum((r.body_mass * -(com_z + 0.30))[3:]))
    assert hold_shoulder == pytest.approx(16.24, abs=0.01)  # the value documented in arm7.urdf
    assert r.torque_limit_np[0] >= 2 * hold_shoulder and r.torque_limit_np[1] >= 2 * hold_shoulder
    assert r.torque_limit_np[3] >= 2 * hold_elbow
    assert 2.0 <= r.body_mass[2] <= 3.0 and 1.0 <= r.body_mass[3] <= 2.0 and r.body_mass[6] == 0.5
    # gravity acts: not all axes parallel to gravity
    assert np.any(np.abs(r.joint_axis @ np.array([0, 0, 1.0])) < 0.5)


# ---- errors ---------------------------------------------------------------------------------------

def test_unknown_name_lists_available_robots():
    with pytest.raises(ValueError, match="unknown robot 'nope'.*arm7.*planar3"):
        load_robot("nope")


def test_missing_file_is_reported(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        load_robot(tmp_path / "absent.urdf")


def test_malformed_urdf_names_the_file(tmp_path):
    bad = tmp_path / "broken.urdf"
    bad.write_text("<robot name='x'><link name='a'></robot>")
    with pytest.raises(ValueError, match=r"^broken\.urdf: malformed XML"):
        load_robot(bad)


def test_missing_inertia_names_file_and_link(tmp_path):
    text = (URDF_DIR / "arm7.urdf").read_text()
    start = text.index('<link name="forearm">')
    i0 = text.index("<inertial>", start)
    i1 = text.index("</inertial>", start) + len("</inertial>")
    p = tmp_path / "arm7.urdf"
    p.write_text(text[:i0] + text[i1:])
    with pytest.raises(ValueError, match=re.escape("arm7.urdf: link 'forearm' has no <inertial>")):
        load_robot(p)


@pytest.mark.parametrize("inertia,why", [
    ('ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.003"', "triangle inequality"),
    ('ixx="0.001" ixy="0" ixz="0" iyy="-0.001" iyz="0" izz="0.001"', "positive definite"),
])
def test_unphysical_inertia_names_the_link(tmp_path, inertia, why):
    text = (URDF_DIR / "planar3.urdf").read_text()
    text = text.replace('ixx="0.000265" ixy="0" ixz="0" iyy="0.0029591666666666667" iyz="0" '
                        'izz="0.0029591666666666667"', inertia)
    p = tmp_path / "p3.urdf"
    p.write_text(text)
    with pytest.raises(ValueError, match=rf"p3\.urdf: link 'link2' <inertial>: .*{why}"):
        load_robot(p)


def test_bad_joint_element_is_named(tmp_path):
    text = (URDF_DIR / "planar3.urdf").read_text().replace('effort="3.0" velocity="10.0"', 'velocity="10.0"', 1)
    p = tmp_path / "p3.urdf"
    p.write_text(text)
    with pytest.raises(ValueError, match=r"p3\.urdf: joint 'joint1' <limit> is missing attribute 'effort'"):
        load_robot(p)


def test_q_shape_error(planar3):
    with pytest.raises(ValueError, match=r"q must have shape \[\.\.\., 3\]"):
        planar3.fk(torch.zeros(2, 4, dtype=F64))


# ---- folding with rotated fixed joints, and a general rpy chain -----------------------------------

FOLD_URDF = """<?xml version="1.0"?>
<robot name="fold">
  <link name="base"/>
  <joint name="j1" type="revolute">
    <parent link="base"/><child link="a"/>
    <origin xyz="0.1 -0.2 0.3" rpy="0.3 -0.4 0.5"/>
    <axis xyz="1 2 2"/>
    <limit lower="-1" upper="1" effort="5" velocity="2"/>
    <dynamics damping="0.25"/>
  </joint>
  <link name="a">
    <inertial><origin xyz="0.05 0 0"/><mass value="2.0"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.025"/></inertial>
  </link>
  <joint name="weld" type="fixed">
    <parent link="a"/><child link="b"/>
    <origin xyz="0.2 0 0" rpy="0 0 1.5707963267948966"/>
  </joint>
  <link name="b">
    <inertial><origin xyz="0 0.1 0"/><mass value="1.0"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.002" iyz="0" izz="0.0025"/></inertial>
  </link>
  <joint name="j2" type="continuous">
    <parent link="b"/><child link="c"/>
    <origin xyz="0.3 0.1 -0.05" rpy="-0.7 0.2 0.1"/>
    <axis xyz="0 1 0"/>
    <limit effort="5" velocity="2"/>
  </joint>
  <link name="c">
    <inertial><mass value="0.5"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="tool" type="fixed">
    <parent link="c"/><child link="tip"/><origin xyz="0 0 0.12" rpy="0.1 0.2 0.3"/>
  </joint>
  <link name="tip"><inertial><mass value="0"/>
    <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
</robot>
"""


@pytest.fixture(scope="module")
def fold_robot(tmp_path_factory):
    p = tmp_path_factory.mktemp("fold") / "fold.urdf"
    p.write_text(FOLD_URDF)
    return load_robot(p)


def test_fixed_joint_folding_rotates_and_shifts_inertia(fold_robot):
    r = fold_robot
    assert r.joint_names == ("j1", "j2") and r.ee_link == "tip" and r.n_joints == 2
    np.testing.assert_allclose(r.joint_axis[0], np.array([1, 2, 2]) / 3.0)
    assert r.joint_upper[1] == math.inf and r.joint_damping_np.tolist() == [0.25, 0.0]
    # link b sits at (0.2, 0, 0) rotated +90 deg about z: its COM (0, 0.1, 0) -> (0.1, 0, 0) in a,
    # and its principal axes swap x <-> y
    ca, cb = np.array([0.05, 0, 0]), np.array([0.2 - 0.1, 0.0, 0.0])
    c = (2.0 * ca + 1.0 * cb) / 3.0
    Ia = np.diag([0.01, 0.02, 0.025])
    Ib = np.diag([0.002, 0.001, 0.0025])

    def shift(m, d):
        return m * (d @ d * np.eye(3) - np.outer(d, d))

    expect = Ia + shift(2.0, ca - c) + Ib + shift(1.0, cb - c)
    assert r.body_mass[0] == pytest.approx(3.0)
    np.testing.assert_allclose(r.body_com[0], c, atol=1e-15)
    np.testing.assert_allclose(r.body_inertia[0], expect, atol=1e-15)
    # joint 2 origin is composed through the weld
    weld = np.eye(4)
    weld[:3, :3] = rodrigues([0, 0, 1], math.pi / 2)
    weld[:3, 3] = [0.2, 0, 0]
    T_j2 = np.eye(4)
    T_j2[:3, :3] = rodrigues([0, 0, 1], 0.1) @ rodrigues([0, 1, 0], 0.2) @ rodrigues([1, 0, 0], -0.7)
    T_j2[:3, 3] = [0.3, 0.1, -0.05]
    np.testing.assert_allclose(r.joint_origin[1], weld @ T_j2, atol=1e-15)


def test_pk_fk_matches_product_on_rpy_chain(fold_robot):
    q = torch.tensor([[0.3, -1.2], [-0.9, 2.5]], dtype=F64)
    T = fold_robot.fk(q)
    for b in range(2):
        _, ref = product_fk(fold_robot, q[b].numpy())
        np.testing.assert_allclose(T[b].numpy(), ref, atol=1e-14)


# ---- kinematics ------------------------------------------------------------------------------------

def test_planar3_fk_matches_closed_form(planar3):
    q = random_q(planar3, 64)
    T = planar3.fk(q)
    lengths = [0.335, 0.27, 0.195]
    cum = torch.cumsum(q, dim=1)
    x = sum(l * torch.cos(cum[:, i]) for i, l in enumerate(lengths))
    y = sum(l * torch.sin(cum[:, i]) for i, l in enumerate(lengths))
    torch.testing.assert_close(T[:, 0, 3], x, atol=1e-14, rtol=0)
    torch.testing.assert_close(T[:, 1, 3], y, atol=1e-14, rtol=0)
    torch.testing.assert_close(T[:, 2, 3], torch.zeros(64, dtype=F64), atol=1e-15, rtol=0)
    yaw = torch.atan2(T[:, 1, 0], T[:, 0, 0])
    torch.testing.assert_close(torch.remainder(yaw - cum[:, 2] + math.pi, 2 * math.pi) - math.pi,
                               torch.zeros(64, dtype=F64), atol=1e-13, rtol=0)


@pytest.mark.parametrize("name", ["planar3", "arm7"])
def test_fk_and_link_poses_match_product_of_chain_parameters(name):
    r = load_robot(name)
    q = random_q(r, 16, seed=1)
    T = r.fk(q)
    P = r.link_poses(q)
    assert P.shape == (16, r.n_joints + 2, 4, 4)
    for b in range(16):
        bodies, ee = product_fk(r, q[b].numpy())
        np.testing.assert_allclose(T[b].numpy(), ee, atol=1e-14)
        np.testing.assert_allclose(P[b, 0].numpy(), np.eye(4), atol=0)
        np.testing.assert_allclose(P[b, 1:-1].numpy(), bodies, atol=1e-14)
        np.testing.assert_allclose(P[b, -1].numpy(), ee, atol=1e-14)


@pytest.mark.parametrize("name", ["planar3", "arm7"])
def test_jacobian_matches_finite_differences(name):
    r = load_robot(name)
    q = random_q(r, 8, seed=2)
    J = r.ee_jacobian(q)
    assert J.shape == (8, 6, r.n_joints) and J.dtype == F64
    h = 1e-6
    dT = central_jacobian(r.fk, q, h)  # [8, 4, 4, n]
    for j in range(r.n_joints):
        dp = dT[:, :3, 3, j]
        dR = dT[:, :3, :3, j]
        W = dR @ r.fk(q)[:, :3, :3].transpose(1, 2)  # skew(omega)
        omega = torch.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], dim=1)
        torch.testing.assert_close(J[:, :3, j], dp, atol=1e-8, rtol=0)
        torch.testing.assert_close(J[:, 3:, j], omega, atol=1e-8, rtol=0)


def test_fk_batch_shapes_dtypes_and_autograd(arm7):
    q = random_q(arm7, 6, seed=3)
    T = arm7.fk(q)
    torch.testing.assert_close(arm7.fk(q[0]), T[0])
    torch.testing.assert_close(arm7.fk(q.reshape(2, 3, 7)), T.reshape(2, 3, 4, 4))
    assert arm7.ee_jacobian(q.reshape(2, 3, 7)).shape == (2, 3, 6, 7)
    T32 = arm7.fk(q.float())
    assert T32.dtype == torch.float32
    torch.testing.assert_close(T32.double(), T, atol=1e-5, rtol=0)
    qg = q.clone().requires_grad_(True)
    arm7.fk(qg)[:, :3, 3].sum().backward()
    torch.testing.assert_close(qg.grad, arm7.ee_jacobian(q)[:, :3, :].sum(1), atol=1e-12, rtol=0)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_fk_on_cuda_matches_cpu(arm7):
    q = random_q(arm7, 32, seed=4)
    torch.testing.assert_close(arm7.fk(q.cuda()).cpu(), arm7.fk(q), atol=1e-12, rtol=0)
    torch.testing.assert_close(arm7.ee_jacobian(q.cuda()).cpu(), arm7.ee_jacobian(q), atol=1e-12, rtol=0)


# ---- geometry -----------------------------------------------------------------------------------

def test_collision_shapes_meshes_and_fcl_objects(planar3, arm7):
    import fcl

    assert [s.kind for s in planar3.collision_shapes] == ["cylinder"] * 3
    assert [s.kind for s in arm7.collision_shapes] == ["capsule"] * 3
    assert planar3.shape_bodies == (0, 1, 2)
    meshes = planar3.collision_meshes()
    for m, s in zip(meshes, planar3.collision_shapes):
        assert m.is_watertight
        # a 24-gon prism has area 24/(2 pi) sin(2 pi / 24) of the circle
        poly = 24 / (2 * math.pi) * math.sin(2 * math.pi / 24)
        assert m.volume == pytest.approx(poly * math.pi * s.radius**2 * s.length, rel=1e-9)
    # at q: link2's cylinder spans 0.335 + [0.035, 0.235] along the rotated link direction
    q = torch.tensor([0.4, -0.3, 0.2], dtype=F64)
    m2 = planar3.collision_meshes(q)[1]
    th = 0.4 - 0.3
    c = np.array([0.335 * math.cos(0.4) + 0.135 * math.cos(th), 0.335 * math.sin(0.4) + 0.135 * math.sin(th), 0])
    np.testing.assert_allclose(m2.vertices.mean(0), c, atol=1e-12)
    objs = arm7.fcl_objects(torch.zeros(7, dtype=F64))
    assert len(objs) == 3 and all(isinstance(o, fcl.CollisionObject) for o in objs)
    # hanging arm: the forearm capsule centre is 0.30 + 0.14 m below the shoulder
    np.testing.assert_allclose(objs[1].getTranslation(), [0, 0, -0.44], atol=1e-15)
    capsule = arm7.collision_meshes()[0]
    assert capsule.bounds[:, 2] == pytest.approx([-0.30, 0.0], abs=1e-12)
