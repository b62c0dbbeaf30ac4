"""The reaching task: conditions, the state map from kinematics, its Jacobian, reachability."""
import math
from dataclasses import replace

import pytest
import torch

from dgps.config import ConditionConfig, compose, validate, validate_task
from dgps.dynamics.central_differences import central_jacobian
from dgps.task.reaching import ReachingTask, rotation_log, rpy_matrix, so3_left_jacobian_inv, wrap_angle

F64 = torch.float64
L1, L2, L3 = 0.335, 0.27, 0.195  # docs/design.md section 4.1


def _task_config(name, *overrides):
    """conf/task/<name>.yaml's task (with `overrides`), composed and validated."""
    return compose([f"task={name}", *overrides]).task


@pytest.fixture(scope="module")
def planar():
    return ReachingTask.from_config(_task_config("planar3"))


@pytest.fixture(scope="module")
def arm():
    """arm7 with rotation vectors (task.rotation=log), the features most tests here check;
    arm7's default, "matrix", is tested by name."""
    return ReachingTask.from_config(_task_config("arm7", "task.rotation=log"))


def _planar_chain(q):
    """Closed-form planar FK: joint positions [..., 4, 2] (base, j2, j3, EE) and EE yaw."""
    a1 = q[..., 0]
    a2 = a1 + q[..., 1]
    a3 = a2 + q[..., 2]
    p0 = torch.zeros(*q.shape[:-1], 2, dtype=q.dtype)
    p1 = p0 + L1 * torch.stack([a1.cos(), a1.sin()], -1)
    p2 = p1 + L2 * torch.stack([a2.cos(), a2.sin()], -1)
    p3 = p2 + L3 * torch.stack([a3.cos(), a3.sin()], -1)
    return torch.stack([p0, p1, p2, p3], -2), a3


def _seg_dist(c, a, b):
    """Distance from points c [..., D] to segments a-b [..., D]."""
    ab = b - a
    t = (((c - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-300)).clamp(0, 1)
    return (c - (a + t[..., None] * ab)).norm(dim=-1)


def _rodrigues(rv):
    th = rv.norm(dim=-1, keepdim=True)
    k = rv / th
    K = torch.zeros(*rv.shape[:-1], 3, 3, dtype=rv.dtype)
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K = K - K.mT
    s, c = th.sin()[..., None], th.cos()[..., None]
    return torch.eye(3, dtype=rv.dtype) + s * K + (1 - c) * K @ K


# ---------------------------------------------------------------------------- conditions
def test_planar_conditions_match_design(planar):
    assert planar.n_train == 4 and len(planar.test) == 1 and planar.dX == 12 and planar.dU == 3
    q0 = torch.tensor([-90.0, 20.0, 2.0], dtype=F64) * math.pi / 180
    targets = [(0.369, 0.651, 83.9), (0.391, 0.655, 81.4), (0.330, 0.686, 85.3), (0.643, 0.449, 51.5),
               (0.199, 0.717, 97.9)]
    obstacles = [(0.655, -0.058), (0.696, -0.062), (0.693, -0.093), (0.678, -0.013), (0.678, -0.088)]
    for c, (tx, ty, tyaw), (ox, oy) in zip(planar.conditions, targets, obstacles):
        torch.testing.assert_close(c.q0, q0)
        torch.testing.assert_close(c.target_pose[:2, 3], torch.tensor([tx, ty], dtype=F64))
        yaw = math.atan2(c.target_pose[1, 0], c.target_pose[0, 0])
        assert abs(yaw - math.radians(tyaw)) < 1e-12
        torch.testing.assert_close(c.obstacle_position, torch.tensor([ox, oy, 0.0], dtype=F64))
    assert planar.obstacle_radius == 0.05
    assert planar.cost.config.w3 == 2.0e6 and planar.cost.config.d_safe == 0.15


def test_planar_targets_reachable_within_joint_limits(planar):
    # closed-form IK of the 3-link arm for the full pose (x, y, yaw)
    for c in planar.conditions:
        x, y = c.target_pose[:2, 3].tolist()
        phi = math.atan2(c.target_pose[1, 0], c.target_pose[0, 0])
        assert math.hypot(x, y) < L1 + L2 + L3
        wx, wy = x - L3 * math.cos(phi), y - L3 * math.sin(phi)
        c2 = (wx * wx + wy * wy - L1 * L1 - L2 * L2) / (2 * L1 * L2)
        assert abs(c2) <= 1.0
        found = False
        for q2 in (math.acos(c2), -math.acos(c2)):
            q1 = math.atan2(wy, wx) - math.atan2(L2 * math.sin(q2), L1 + L2 * math.cos(q2))
            q = torch.tensor([q1, q2, 0.0], dtype=F64)
            q[2] = wrap_angle(torch.tensor(phi - q1 - q2, dtype=F64))
            if (q.abs() <= 2.18).all():
                pts, yaw = _planar_chain(q)
                torch.testing.assert_close(pts[-1], torch.tensor([x, y], dtype=F64))
                found = True
        assert found, "no IK branch within the joint limits"


def test_planar_initial_arm_clears_every_obstacle(planar):
    link_r = 0.025
    for c in planar.conditions:
        pts, _ = _planar_chain(c.q0)
        o = c.obstacle_position[:2]
        d = _seg_dist(o.expand(3, 2), pts[:-1], pts[1:]).min()
        assert d > planar.obstacle_radius + link_r + 0.05
        # the initial EE is outside the hinge zone too
        x0 = planar.initial_state(planar.conditions.index(c))
        assert planar.cost.distance(x0) > planar.cost.config.d_safe


def test_arm7_conditions_reachable_by_damped_least_squares(arm):
    # IK on the task's own target error g = (p - p_t, log(R_t' R)) with its Jacobian, from q0,
    # clamped to the joint limits: the target pose (position and orientation) is reached
    lo = torch.as_tensor(arm.robot.joint_lower, dtype=F64)
    hi = torch.as_tensor(arm.robot.joint_upper, dtype=F64)
    n = 7
    assert arm.n_train == 4 and len(arm.test) == 1 and arm.dX == 26 and arm.dU == 7
    idx = list(range(len(arm.conditions)))  # all conditions at once, one batch element each
    q = torch.stack([c.q0 for c in arm.conditions])
    zero = torch.zeros_like(q)
    for it in range(100):
        e = arm.state(q, zero, idx)[:, 14:20]
        if e.norm(dim=-1).max() < 1e-10:
            break
        J = arm.state_jacobian(q, zero, idx)[:, 14:20, :n]
        dq = (J.mT @ torch.linalg.solve(J @ J.mT + 1e-6 * torch.eye(6, dtype=F64), e[..., None]))[..., 0]
        q = torch.minimum(torch.maximum(q - dq, lo), hi)
    T = arm.ee_pose(q)
    for i, c in enumerate(arm.conditions):
        assert (T[i, :3, 3] - c.target_position).norm() < 1e-6
        assert rotation_log(c.target_pose[:3, :3].T @ T[i, :3, :3]).norm() < 1e-6


def test_arm7_obstacle_halfway_and_clear_of_initial_arm(arm):
    caps = max(s.radius for s in arm.robot.collision_shapes)
    s = torch.linspace(0, 1, 50, dtype=F64)[:, None]
    for c in arm.conditions:
        hand0 = arm.ee_pose(c.q0[None])[0, :3, 3]
        mid = 0.5 * (hand0 + c.target_position)
        assert (c.obstacle_position - mid).norm() < 2e-3
        frames = arm.robot.link_poses(c.q0[None])[0, :, :3, 3]  # base, bodies, EE
        pts = torch.cat([a + (b - a) * s for a, b in zip(frames[:-1], frames[1:])])
        op = pts - c.obstacle_position
        x = torch.zeros(len(pts), 26, dtype=F64)
        x[:, 20:23] = op
        d = arm.cost.distance(x)
        assert d.min() > caps + 0.02  # links (as capsules of the largest radius) clear the cylinder
        assert 0.35 < (c.target_position - hand0).norm() < 0.6


# ---------------------------------------------------------------------------- state
def test_planar_state_matches_closed_form_fk(planar):
    g = torch.Generator().manual_seed(0)
    q = (torch.rand(50, 3, generator=g, dtype=F64) * 2 - 1) * 2.18
    qd = torch.randn(50, 3, generator=g, dtype=F64)
    c = planar.conditions[2]
    x = planar.state(q, qd, 2)
    pts, yaw = _planar_chain(q)
    ee = pts[:, -1]
    tyaw = math.atan2(c.target_pose[1, 0], c.target_pose[0, 0])
    torch.testing.assert_close(x[:, :3], q, rtol=0, atol=0)
    torch.testing.assert_close(x[:, 3:6], qd, rtol=0, atol=0)
    torch.testing.assert_close(x[:, 6:8], ee - c.target_pose[:2, 3], rtol=0, atol=1e-12)
    torch.testing.assert_close(x[:, 9:11], ee - c.obstacle_position[:2], rtol=0, atol=1e-12)
    # yaw components (default "unwrapped"): the closed form's continuous yaw sum(q), no cut
    torch.testing.assert_close(x[:, 8], q.sum(-1) - tyaw, rtol=0, atol=1e-12)
    torch.testing.assert_close(x[:, 11], q.sum(-1), rtol=0, atol=1e-12)
    assert (x[:, 8] < -math.pi).any()  # the sample spread crosses the cut a wrapped yaw would have
    # "wrapped": equal to the closed form modulo 2 pi and inside (-pi, pi]
    xw = ReachingTask.from_config(_task_config("planar3", "task.yaw=wrapped")).state(q, qd, 2)
    torch.testing.assert_close(xw[:, :8], x[:, :8], rtol=0, atol=0)
    for col, ref in ((8, yaw - tyaw), (11, yaw)):
        diff = xw[:, col] - ref
        torch.testing.assert_close(torch.remainder(diff + math.pi, 2 * math.pi) - math.pi,
                                   torch.zeros(50, dtype=F64), rtol=0, atol=1e-12)
        assert (xw[:, col] > -math.pi).all() and (xw[:, col] <= math.pi).all()


def test_unwrapped_yaw_refuses_a_non_planar_chain():
    """task.yaw = 'unwrapped' needs yaw = yaw0 + sum(+-q_i); a robot whose axes are not all
    vertical is refused with a message naming the option."""
    from robots import load_robot

    from dgps.task.reaching import _planar_yaw_line

    with pytest.raises(ValueError, match="task.yaw"):
        _planar_yaw_line(load_robot("arm7"))
    assert _planar_yaw_line(load_robot("planar3")) == (0.0, 1.0, 1.0, 1.0)


def test_yaw_wrap():
    a = torch.tensor([math.pi, -math.pi, 3 * math.pi, -3 * math.pi + 0.1, 0.3, -0.3, 7.0], dtype=F64)
    w = wrap_angle(a)
    torch.testing.assert_close(w, torch.tensor([math.pi, math.pi, math.pi, -math.pi + 0.1, 0.3, -0.3,
                                                7.0 - 2 * math.pi], dtype=F64), rtol=0, atol=1e-12)


def test_planar_yaw_error_wraps_across_pi_only_when_wrapped(planar):
    # EE yaw -170 deg vs target yaw +170 deg: wrapped, the error is +20 deg; unwrapped (the
    # default) it is the continuous -340 deg that the joints must actually turn on this branch
    tgt = torch.eye(4, dtype=F64)
    tgt[:3, :3] = rpy_matrix(torch.tensor([0.0, 0.0, math.radians(170.0)], dtype=F64))
    q = torch.tensor([[math.radians(-170.0), 0.0, 0.0]], dtype=F64)
    wrapped = ReachingTask.from_config(_task_config("planar3", "task.yaw=wrapped"))
    for task, err in ((wrapped, 20.0), (planar, -340.0)):
        x = task.state(q, torch.zeros_like(q), target=tgt, obstacle=torch.zeros(3, dtype=F64))
        assert abs(x[0, 8].item() - math.radians(err)) < 1e-12
        assert abs(x[0, 11].item() - math.radians(-170.0)) < 1e-12


def test_arm7_state_layout(arm):
    g = torch.Generator().manual_seed(1)
    q = arm.conditions[0].q0 + 0.3 * torch.randn(20, 7, generator=g, dtype=F64)
    qd = torch.randn(20, 7, generator=g, dtype=F64)
    c = arm.conditions[1]
    x = arm.state(q, qd, 1)
    T = arm.robot.fk(q)
    torch.testing.assert_close(x[:, 14:17], T[:, :3, 3] - c.target_position)
    torch.testing.assert_close(x[:, 20:23], T[:, :3, 3] - c.obstacle_position)
    # rotation parts: exp of the rotation vectors reproduces R_t' R and R
    torch.testing.assert_close(_rodrigues(x[:, 17:20]), c.target_pose[:3, :3].T @ T[:, :3, :3], rtol=0, atol=1e-10)
    torch.testing.assert_close(_rodrigues(x[:, 23:26]), T[:, :3, :3], rtol=0, atol=1e-10)


def test_rotation_log_inverts_exp_including_near_pi_and_zero():
    g = torch.Generator().manual_seed(2)
    axis = torch.randn(40, 3, generator=g, dtype=F64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    ang = torch.cat([torch.rand(30, generator=g, dtype=F64) * 3.1,
                     torch.tensor([1e-8, 1e-5, 0.3, 2.6, 2.7, 3.0, 3.1, 3.14, 3.1415, 3.14159], dtype=F64)])
    rv = axis * ang[:, None]
    torch.testing.assert_close(rotation_log(_rodrigues(rv)), rv, rtol=0, atol=1e-8)
    # within 1e-6 rad of pi (sin(angle)^2 below the series threshold) and at pi, where the axis
    # sign is arbitrary: the angle and the rotation are still right
    at_pi = axis[:3] * torch.tensor([math.pi - 1e-7, math.pi - 1e-9, math.pi], dtype=F64)[:, None]
    got = rotation_log(_rodrigues(at_pi))
    torch.testing.assert_close(got.norm(dim=-1), at_pi.norm(dim=-1), rtol=0, atol=1e-8)
    torch.testing.assert_close(_rodrigues(got), _rodrigues(at_pi), rtol=0, atol=1e-8)
    # finite gradient at the identity
    R = torch.eye(3, dtype=F64).requires_grad_(True)
    rotation_log(R).sum().backward()
    assert torch.isfinite(R.grad).all()


def test_so3_left_jacobian_inverse_matches_finite_differences():
    # d log(exp([w]x) R) / dw at w = 0, for small (series branch), moderate and large angles
    phis = torch.tensor([[1e-5, -2e-5, 3e-5], [0.01, 0.0, -0.02], [0.5, -0.3, 0.8], [1.0, 2.0, -1.5]], dtype=F64)
    h = 1e-7
    for phi in phis:
        R = _rodrigues(phi[None])[0] if phi.norm() > 0 else torch.eye(3, dtype=F64)
        fd = central_jacobian(lambda w: rotation_log(_rodrigues(w[None])[0] @ R), torch.zeros(3, dtype=F64), h)
        torch.testing.assert_close(so3_left_jacobian_inv(phi), fd, rtol=0, atol=1e-7)


@pytest.mark.parametrize("which", ["planar", "arm", "arm_matrix"])
def test_state_jacobian_matches_finite_differences(which, planar, arm):
    task = planar if which == "planar" else arm
    if which == "arm_matrix":
        task = replace(arm, rotation="matrix")
    n = task.robot.n_joints
    g = torch.Generator().manual_seed(3)
    q = task.conditions[0].q0 + 0.4 * torch.randn(6, n, generator=g, dtype=F64)
    qd = torch.randn(6, n, generator=g, dtype=F64)
    J = task.state_jacobian(q, qd, 1)
    assert tuple(J.shape) == (6, task.dX, 2 * n)
    h = 1e-6
    fd = central_jacobian(lambda s: task.state(s[:, :n], s[:, n:], 1), torch.cat([q, qd], -1), h)
    torch.testing.assert_close(J, fd, rtol=0, atol=1e-7)


def test_batched_conditions_and_shapes(planar):
    g = torch.Generator().manual_seed(4)
    q = torch.randn(4, 5, 2, 3, generator=g, dtype=F64)
    qd = torch.randn(4, 5, 2, 3, generator=g, dtype=F64)
    x = planar.state(q, qd, [0, 1, 2, 3])
    assert tuple(x.shape) == (4, 5, 2, 12)
    for m in range(4):
        torch.testing.assert_close(x[m], planar.state(q[m], qd[m], m))
    J = planar.state_jacobian(q, qd, [0, 1, 2, 3])
    assert tuple(J.shape) == (4, 5, 2, 12, 6)
    torch.testing.assert_close(J[2], planar.state_jacobian(q[2], qd[2], 2))


def test_config_with_replaced_fields_and_errors(planar):
    """A task config (dgps.config.TaskConfig) with fields replaced is built as it is; a bad one is
    refused by the one validator (dgps.config.validate / validate_task), naming the field."""
    c = compose()
    one = ConditionConfig([-90, 20, 2], [0.369, 0.651, 83.9], [0.655, -0.058])  # ints, as a user may write them
    cfg = replace(c.task, train=[one], test=[], cost=replace(c.task.cost, w6=10.0))
    t = ReachingTask.from_config(cfg, robot=planar.robot)
    assert t.n_train == 1 and t.cost.config.w6 == 10.0 and t.cost.config.w1 == 1.0e4
    torch.testing.assert_close(t.conditions[0].target_pose, planar.conditions[0].target_pose)
    sc = replace(c.task, train=[ConditionConfig([-90.0, 20.0, 2.0], [0.3, 0.6, 80.0], [0.6, 0.0])])
    assert ReachingTask.from_config(sc, robot=planar.robot).n_train == 1
    bad = replace(c, task=replace(c.task, train=[ConditionConfig([-90.0, 20.0], [0.3, 0.6, 80.0], [0.6, 0.0])]))
    with pytest.raises(ValueError, match=r"train\[0\]\.q0"):
        validate_task(bad)
    bad = replace(c, task=replace(c.task, train=[ConditionConfig([-90.0, 20.0, 2.0], [0.3, 0.6], [0.6, 0.0])]))
    with pytest.raises(ValueError, match=r"train\[0\]\.target"):
        validate_task(bad)
    with pytest.raises(ValueError, match="train"):
        validate(replace(c, task=replace(c.task, train=[])))
    q = torch.zeros(2, 3, dtype=F64)
    with pytest.raises(ValueError, match="condition"):
        planar.state(q, q, 7)
    with pytest.raises(ValueError, match="qd"):
        planar.state(q, q[:, :2], 0)
    with pytest.raises(ValueError, match="condition"):
        planar.state(q, q)


@pytest.mark.parametrize("which", ["planar", "arm"])
def test_warp_fk_gives_the_same_states_as_pytorch_kinematics(which, planar, arm):
    # the loop swaps pytorch-kinematics for the simulator's Warp FK (ReachingTask.with_fk); the
    # state features, and so everything downstream, must agree
    from physics import ArmDynamics

    task = planar if which == "planar" else arm
    sim = ArmDynamics(task.robot, 0.03, 2)
    fast = task.with_fk(sim.ee_pose, sim.device)
    g = torch.Generator().manual_seed(0)
    n = task.robot.n_joints
    q = (torch.rand(7, n, generator=g, dtype=torch.float64) - 0.5) * 3.0
    qd = torch.randn(7, n, generator=g, dtype=torch.float64)
    cond = torch.arange(7) % len(task.conditions)
    assert fast.fk is not None and task.fk is None
    x_ref, x_fast = task.state(q, qd, cond), fast.state(q, qd, cond)
    assert torch.allclose(x_ref, x_fast, rtol=0, atol=1e-10)
    # float32 or autograd inputs fall back to pytorch-kinematics
    q32 = q.float()
    assert torch.allclose(fast.ee_pose(q32), task.ee_pose(q32))


@pytest.mark.parametrize("which", ["planar", "arm"])
def test_pose_state_fn_is_bitwise_state_from_pose_and_state(which, planar, arm):
    # rollouts fix the targets' terms once (pose_state_fn); the states must not change by a bit
    task = planar if which == "planar" else arm
    g = torch.Generator().manual_seed(1)
    n = task.robot.n_joints
    q = (torch.rand(9, n, generator=g, dtype=torch.float64) - 0.5) * 3.0
    qd = torch.randn(9, n, generator=g, dtype=torch.float64)
    cond = torch.arange(9) % len(task.conditions)
    tgt, obs = task.condition_frames(cond)
    pose = task.ee_pose(q)
    x = task.pose_state_fn(tgt, obs)(q, qd, pose)
    assert torch.equal(x, task.state_from_pose(q, qd, pose, target=tgt, obstacle=obs))
    assert torch.equal(x, task.state(q, qd, cond))


def test_matrix_rotation_features_are_continuous_through_pi_where_the_log_jumps(arm):
    """task.rotation = "matrix": a path of end-effector rotations about the target through 180 deg
    moves the features by a small step; the rotation vector flips there (a jump of about 2 pi).
    The cost's default weights make |g|^2 the same as the rotation vector's near the target."""
    from dgps.task.reaching import rotation_log
    mat = replace(arm, rotation="matrix")
    assert mat.dX == arm.dX + 12 and mat.layout.g_slice.stop - mat.layout.g_slice.start == 12
    axis = torch.tensor([0.3, -0.5, 0.8], dtype=F64)
    axis = axis / axis.norm()
    Rt = mat.conditions[0].target_pose[:3, :3]
    angles = torch.tensor([math.pi - 0.01, math.pi + 0.01], dtype=F64)
    K = torch.zeros(3, 3, dtype=F64)
    K[0, 1], K[0, 2], K[1, 2] = -axis[2], axis[1], -axis[0]
    K = K - K.mT
    R_rel = [torch.eye(3, dtype=F64) + a.sin() * K + (1 - a.cos()) * K @ K for a in angles]
    feats_m = [(R - torch.eye(3, dtype=F64)).flatten() for R in R_rel]
    feats_l = [rotation_log(R) for R in R_rel]
    assert float((feats_m[1] - feats_m[0]).norm()) < 0.05
    assert float((feats_l[1] - feats_l[0]).norm()) > 6.0
    # the state's g rotation entries are those of R_t' R_ee - I
    q = mat.conditions[0].q0[None]
    x = mat.state(q, torch.zeros_like(q), 0)[0]
    R_ee = mat.ee_pose(q)[0, :3, :3]
    torch.testing.assert_close(x[mat.layout.g_slice][3:], (Rt.mT @ R_ee - torch.eye(3, dtype=F64)).flatten())
    # near the target |g|^2 (default weights) equals the rotation vector's to second order
    small = 1e-3
    Rs = torch.eye(3, dtype=F64) + math.sin(small) * K + (1 - math.cos(small)) * K @ K
    w = torch.tensor(mat.cost._g_weights[3:], dtype=F64)
    g2 = float((w * (Rs - torch.eye(3, dtype=F64)).flatten() ** 2).sum())
    assert g2 == pytest.approx(small ** 2, rel=1e-5)
