"""The reaching task with a cylinder obstacle: conditions, the state map and its Jacobian.

A condition i is (q0 [n], target pose [4, 4], obstacle pose [4, 4]); the obstacle is a vertical
cylinder (yaw 0) centred at the obstacle position. The state (docs/design.md section 4.3, paper V-A/V-B) is

    planar, e.g. planar3 (dX = 12): x = [q (3), qd (3), g (3), o (3)]
        g = (ee_x - t_x, ee_y - t_y, ee_yaw - t_yaw),  o = (ee_x - o_x, ee_y - o_y, ee_yaw)
    spatial, e.g. arm7 (dX = 26):    x = [q (7), qd (7), g (6), o (6)]
        g = (p_ee - p_t, log(R_t' R_ee)),                     o = (p_ee - p_o, log(R_ee))

(planar: a robot whose end effector moves in a horizontal plane, every joint axis along z, read off
the model by `robots.planar.moves_in_horizontal_plane`, or as `task.planar` forces; spatial: any
other) with positions in the base (world) frame; ee_yaw the continuous yaw0 + sum_i a_i q_i of the planar
chain (`task.yaw = "unwrapped"`, the default; t_yaw in (-pi, pi]) or, with `task.yaw = "wrapped"`,
atan2(R_10, R_00) and both yaw terms wrapped to (-pi, pi]; and log the rotation vector (axis * angle, angle in [0, pi]) of a rotation matrix:
the rotation error expressed in the target frame. Everything comes from the robot's forward
kinematics (`robot.fk(q) -> [B, 4, 4]`, pytorch-kinematics), torch float64, differentiable.

Configuration: `dgps.config.TaskConfig` (angles in degrees), as Hydra fills it from conf/task/ and
`dgps.config.validate_task` checks it against the robot; outside a Hydra app
`ReachingTask.from_config(dgps.config.compose(["task=arm7"]).task)`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import torch

from dgps.config import ConditionConfig, CostConfig, TaskConfig, planar_features
from robots.planar import plane_height
from dgps.task.cost import ReachingCost, StateLayout

__all__ = [
    "Condition",
    "ReachingTask",
    "StateLayout",
    "wrap_angle",
    "rotation_log",
    "rpy_matrix",
    "so3_left_jacobian_inv",
]

_F64 = torch.float64


# ---------------------------------------------------------------------------- rotations
def wrap_angle(a: torch.Tensor) -> torch.Tensor:
    """Wrap angles to (-pi, pi] (differentiable away from the cut)."""
    return a - 2 * math.pi * torch.ceil((a - math.pi) / (2 * math.pi))


def rpy_matrix(rpy: torch.Tensor) -> torch.Tensor:
    """URDF roll-pitch-yaw (rad) [..., 3] -> R = Rz(yaw) Ry(pitch) Rx(roll) [..., 3, 3]."""
    r, p, y = rpy.unbind(-1)
    cr, sr, cp, sp, cy, sy = r.cos(), r.sin(), p.cos(), p.sin(), y.cos(), y.sin()
    row0 = torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1)
    row1 = torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1)
    row2 = torch.stack([-sp, cp * sr, cp * cr], -1)
    return torch.stack([row0, row1, row2], -2)


def rotation_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation vector (axis * angle, angle in [0, pi]) of rotation matrices R [..., 3, 3] -> [..., 3].

    Differentiable everywhere except at angle pi (where the axis sign flips): for angles below
    ~150 deg it uses angle / sin(angle) * vee(R - R')/2 (series near 0); above, the axis comes from
    the symmetric part (R + R')/2 - cos(angle) I = (1 - cos) a a', signed by vee(R - R').
    """
    v = 0.5 * torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                           R[..., 1, 0] - R[..., 0, 1]], -1)  # sin(angle) * axis
    c = (0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)).clamp(-1.0, 1.0)
    s2 = (v * v).sum(-1)
    small = s2 < 1e-12
    s = torch.sqrt(torch.where(small, 1.0, s2))
    # the true sin(angle) also where it is tiny: at angle ~pi the angle is atan2(~0, -1) = pi
    # (the gradient-safe s would give atan2(1, -1) = 3 pi / 4); no gradient flows through it there
    ang = torch.atan2(torch.where(small, s2.detach().sqrt(), s), c)
    ratio = torch.where(small, 1.0 + s2 / 6.0, ang / torch.where(small, 1.0, s))
    near_pi = c < -0.85
    # axis from the symmetric part, column of the largest diagonal entry
    B = 0.5 * (R + R.mT) - c[..., None, None] * torch.eye(3, dtype=R.dtype, device=R.device)
    one_m_c = torch.where(near_pi, 1.0 - c, 1.0)
    diag = torch.diagonal(B, dim1=-2, dim2=-1) / one_m_c[..., None]
    k = diag.argmax(-1)
    col = torch.gather(B, -1, k[..., None, None].expand(*k.shape, 3, 1))[..., 0] / one_m_c[..., None]
    dk = torch.gather(diag, -1, k[..., None])[..., 0]
    axis = col / torch.sqrt(torch.where(near_pi, dk, 1.0).clamp_min(1e-300))[..., None]
    sign = torch.where((axis * v).sum(-1) < 0, -1.0, 1.0).to(R.dtype)
    rv_pi = (sign * ang)[..., None] * axis
    return torch.where(near_pi[..., None], rv_pi, ratio[..., None] * v)


def _skew(w: torch.Tensor) -> torch.Tensor:
    """[w]x [..., 3, 3] of vectors w [..., 3]."""
    z = torch.zeros_like(w[..., 0])
    x, y, zz = w.unbind(-1)
    return torch.stack([torch.stack([z, -zz, y], -1), torch.stack([zz, z, -x], -1),
                        torch.stack([-y, x, z], -1)], -2)


def so3_left_jacobian_inv(phi: torch.Tensor) -> torch.Tensor:
    """Inverse left Jacobian of SO(3) at rotation vectors phi [..., 3] -> [..., 3, 3]:
    d phi = Jl^-1(phi) w for exp([phi]x) perturbed on the left by exp([w]x).
    Jl^-1 = I - [phi]x / 2 + (1/th^2 - (1 + cos th) / (2 th sin th)) [phi]x^2."""
    th2 = (phi * phi).sum(-1)
    small = th2 < 1e-6
    th = torch.sqrt(torch.where(small, 1.0, th2))
    coef = torch.where(small, 1.0 / 12.0 + th2 / 720.0,
                       1.0 / torch.where(small, 1.0, th2) - (1 + th.cos()) / (2 * th * th.sin()))
    zero = torch.zeros_like(phi[..., 0])
    K = torch.stack([torch.stack([zero, -phi[..., 2], phi[..., 1]], -1),
                     torch.stack([phi[..., 2], zero, -phi[..., 0]], -1),
                     torch.stack([-phi[..., 1], phi[..., 0], zero], -1)], -2)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye - 0.5 * K + coef[..., None, None] * (K @ K)


def _planar_yaw_line(robot: Any) -> tuple:
    """(yaw0, a_1, ..., a_n) with EE yaw = yaw0 + sum_i a_i q_i (mod 2 pi) for a planar chain
    (every joint axis vertical, a_i = +-1 its direction), read off the kinematics at q = 0 and
    checked at random configurations: a robot whose yaw is not of this form is refused."""
    n = robot.n_joints
    q0 = torch.zeros(1, n, dtype=_F64)
    T0 = robot.fk(q0)[0]
    yaw0 = float(torch.atan2(T0[1, 0], T0[0, 0]))
    wz = robot.ee_jacobian(q0)[0, 5].to(_F64)
    a = torch.round(wz)
    gen = torch.Generator().manual_seed(0)
    q = (torch.rand(16, n, generator=gen, dtype=_F64) * 2 - 1) * math.pi
    T = robot.fk(q)
    err = wrap_angle(torch.atan2(T[:, 1, 0], T[:, 0, 0]) - yaw0 - q @ a)
    if not bool((wz - a).abs().max() < 1e-9) or not bool(err.abs().max() < 1e-9):
        raise ValueError("task.yaw = 'unwrapped': the robot's EE yaw is not yaw0 + sum(+-q_i) (joint axes "
                         "not all vertical); use task.yaw=wrapped")
    return (yaw0, *(float(v) for v in a))


# ---------------------------------------------------------------------------- conditions
# arm7's conditions (conf/task/arm7.yaml) were designed against robots/urdf/arm7.urdf (base = right
# shoulder, x forward, y left, z up; hand at q0 about (0.425, -0.170, -0.289)). Each target pose is
# the hand pose (position m, URDF rpy deg, rounded) of a joint configuration inside the limits; the
# hand moves 0.40-0.54 m towards the robot's left/front. The obstacle (vertical cylinder r 0.06 m,
# height 0.6 m, centre given) sits at the midpoint of the initial and target hand positions; the
# arm's links clear it by >= 0.045 m at q0 and >= 0.025 m at the target configuration. Target
# configurations (rad), for reference: [0.65, -0.26, 0.15, 1.13, -1.56, -0.20, 0.02],
# [0.75, -0.04, 0.47, 1.95, -0.24, 0.22, -0.02], [1.57, -0.29, -1.07, 0.37, 0.70, 0.51, -0.01],
# [0.53, -0.02, 1.11, 1.42, -0.49, 0.22, 0.17], [0.58, -0.22, 0.63, 1.63, 1.65, 0.05, 0.16].
@dataclass(frozen=True, eq=False)
class Condition:
    """q0 [n] rad, target_pose [4, 4], obstacle_pose [4, 4] (rotation identity); float64."""

    q0: torch.Tensor
    target_pose: torch.Tensor
    obstacle_pose: torch.Tensor

    @property
    def obstacle_position(self) -> torch.Tensor:
        return self.obstacle_pose[:3, 3]

    @property
    def target_position(self) -> torch.Tensor:
        return self.target_pose[:3, 3]


def _pose(R: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    T = torch.eye(4, dtype=_F64)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def _condition_from_config(c: ConditionConfig, planar: bool, plane_z: float) -> Condition:
    """A condition of a validated config (`dgps.config.validate_task` checked its lengths);
    planar: target and obstacle in the arm's plane, at height plane_z."""
    q0, tg, ob = list(c.q0), list(c.target), list(c.obstacle)
    q0t = torch.tensor(q0, dtype=_F64) * (math.pi / 180)
    if planar:
        R = rpy_matrix(torch.tensor([0.0, 0.0, math.radians(tg[2])], dtype=_F64))
        target = _pose(R, torch.tensor([tg[0], tg[1], plane_z], dtype=_F64))
        obstacle = _pose(torch.eye(3, dtype=_F64), torch.tensor([ob[0], ob[1], plane_z], dtype=_F64))
    else:
        R = rpy_matrix(torch.tensor(tg[3:], dtype=_F64) * (math.pi / 180))
        target = _pose(R, torch.tensor(tg[:3], dtype=_F64))
        obstacle = _pose(torch.eye(3, dtype=_F64), torch.tensor(ob, dtype=_F64))
    return Condition(q0t, target, obstacle)


# ---------------------------------------------------------------------------- the task
@dataclass(frozen=True, eq=False)
class ReachingTask:
    """Immutable reaching task. `conditions` = train + test (indices 0..n_train-1 are training)."""

    robot: Any
    train: tuple
    test: tuple
    obstacle_radius: float
    obstacle_height: float
    cost_config: CostConfig
    planar: bool
    name: str = ""
    # optional fast forward kinematics q [B, n] -> [B, 4, 4] (the simulator's Warp kernel), used by
    # `ee_pose` for float64 inputs on its device; pytorch-kinematics otherwise (see `with_fk`)
    fk: Any = field(default=None, repr=False)
    fk_device: Any = field(default=None, repr=False)
    # planar yaw features: "unwrapped" (the continuous EE yaw yaw0 + a.q of a planar chain, see
    # `yaw_line`) or "wrapped" (atan2, cut at +-pi; the samples of the paper's conditions straddle
    # the cut, which breaks the fitted dynamics: RESULTS.md, "differences")
    yaw: str = "unwrapped"
    # spatial rotation features: "log" (rotation vectors log(R_t' R), log(R): cut at angle pi, where
    # the axis flips; arm7's condition 0 starts 150 deg from its target, and 20 % of its first
    # samples' steps lie beyond 170 deg) or "matrix" (the entries of R_t' R - I and R - I,
    # continuous everywhere)
    rotation: str = "log"
    cost: ReachingCost = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # the fields' values were checked by dgps.config.validate / validate_task
        object.__setattr__(self, "_yaw_line", _planar_yaw_line(self.robot) if self.planar and
                           self.yaw == "unwrapped" else None)
        object.__setattr__(self, "cost", ReachingCost(self.cost_config, self.layout,
                                                      self.obstacle_radius, self.obstacle_height))

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_config(cls, cfg: TaskConfig, robot: Any = None) -> "ReachingTask":
        """From a validated `dgps.config.TaskConfig` (the loop's cfg.task, or
        `dgps.config.compose([...]).task`). `robot` defaults to `robots.load_robot(cfg.robot)`."""
        if robot is None:
            from robots import load_robot

            robot = load_robot(cfg.robot)
        planar = planar_features(cfg, robot)
        plane_z = plane_height(robot) if planar else 0.0
        train = tuple(_condition_from_config(c, planar, plane_z) for c in cfg.train)
        test = tuple(_condition_from_config(c, planar, plane_z) for c in cfg.test)
        return cls(robot, train, test, float(cfg.obstacle_radius), float(cfg.obstacle_height), cfg.cost, planar,
                   name=cfg.name or cfg.robot, yaw=cfg.yaw, rotation=cfg.rotation)

    # ---------------------------------------------------------------- sizes
    @property
    def conditions(self) -> tuple:
        return tuple(self.train) + tuple(self.test)

    @property
    def n_train(self) -> int:
        return len(self.train)

    @property
    def layout(self) -> StateLayout:
        return StateLayout(self.robot.n_joints, self.planar, 9 if self.rotation == "matrix" else 3)

    @property
    def dX(self) -> int:
        return self.layout.dX

    @property
    def dU(self) -> int:
        return self.layout.dU

    def obstacle(self, i: int):
        """The `physics.distance.CylinderObstacle` of condition i."""
        from physics.distance import CylinderObstacle

        return CylinderObstacle(self.conditions[i].obstacle_position, self.obstacle_radius, self.obstacle_height)

    # ---------------------------------------------------------------- state
    def _targets(self, batch: torch.Size, condition, target, obstacle, dtype, device):
        """Target poses [*batch, 4, 4] and obstacle positions [*batch, 3]."""
        if condition is not None:
            if target is not None or obstacle is not None:
                raise ValueError("condition: give either condition or target/obstacle, not both")
            if isinstance(condition, Condition):
                target, obstacle = condition.target_pose, condition.obstacle_position
            elif isinstance(condition, int) or (torch.is_tensor(condition) and condition.dim() == 0):
                ci = int(condition)
                if not 0 <= ci < len(self.conditions):
                    raise ValueError(f"condition: expected an index in [0, {len(self.conditions)}), got {ci}")
                target, obstacle = self.conditions[ci].target_pose, self.conditions[ci].obstacle_position
            else:  # one index per element of the first batch dimension
                idx = torch.as_tensor(condition, dtype=torch.long).reshape(-1).cpu()  # conditions live on the CPU
                if len(batch) == 0 or idx.shape[0] != batch[0]:
                    raise ValueError(f"condition: expected an int or {batch[:1]} indices, got {list(idx.shape)}")
                if bool(((idx < 0) | (idx >= len(self.conditions))).any()):
                    raise ValueError(f"condition: indices must lie in [0, {len(self.conditions)})")
                tp = torch.stack([c.target_pose for c in self.conditions])[idx]
                op = torch.stack([c.obstacle_position for c in self.conditions])[idx]
                shp = (batch[0],) + (1,) * (len(batch) - 1)
                target, obstacle = tp.reshape(*shp, 4, 4), op.reshape(*shp, 3)
        if target is None or obstacle is None:
            raise ValueError("condition: give a condition index/Condition, or both target [..., 4, 4] and obstacle [..., 3]")
        target = torch.as_tensor(target, dtype=dtype, device=device)
        obstacle = torch.as_tensor(obstacle, dtype=dtype, device=device)
        if target.shape[-2:] != (4, 4):
            raise ValueError(f"target: expected [..., 4, 4], got {list(target.shape)}")
        if obstacle.shape[-1:] != (3,):
            raise ValueError(f"obstacle: expected [..., 3], got {list(obstacle.shape)}")
        try:
            target = target.expand(*batch, 4, 4)
            obstacle = obstacle.expand(*batch, 3)
        except RuntimeError:
            raise ValueError(f"target/obstacle: shapes {list(target.shape)} / {list(obstacle.shape)} do not "
                             f"broadcast to the batch {list(batch)}") from None
        return target, obstacle

    def ee_pose(self, q: torch.Tensor) -> torch.Tensor:
        """End-effector poses: q [..., n] -> [..., 4, 4]."""
        n = self.robot.n_joints
        if not torch.is_tensor(q) or q.shape[-1:] != (n,):
            raise ValueError(f"q: expected a tensor [..., {n}], got {getattr(q, 'shape', type(q))}")
        fk = self.fk
        if fk is not None and q.dtype == torch.float64 and q.device == self.fk_device and \
                not q.requires_grad:
            T = fk(q.reshape(-1, n).contiguous())
        else:
            T = self.robot.fk(q.reshape(-1, n))
        return T.reshape(*q.shape[:-1], 4, 4).to(q.dtype)

    def with_fk(self, fn: Any, device: Any) -> "ReachingTask":
        """The same task with `fn` (float64 q [B, n] on `device` -> EE poses [B, 4, 4]) as its
        forward kinematics, e.g. `physics.ArmDynamics.ee_pose`: one Warp launch per rollout step
        instead of pytorch-kinematics' per-link torch ops (both agree to 1e-12,
        tests/test_robots.py)."""
        return dataclasses.replace(self, fk=fn, fk_device=torch.device(device))

    @property
    def yaw_line(self) -> tuple | None:
        """(yaw0, a_1, ..., a_n): the unwrapped planar EE yaw is yaw0 + sum_i a_i q_i (None when
        the yaw features are wrapped, or the task is spatial)."""
        return self._yaw_line

    def _features(self, q, T, target, obstacle):
        """Pose features [g, o] [..., 2p] from joints q [..., n] and their EE poses T [..., 4, 4]."""
        return self._pose_features(q, T, *self._target_terms(target, obstacle))

    def _target_terms(self, target, obstacle):
        """What the features need of the target poses [..., 4, 4] and obstacles [..., 3]:
        position and yaw (planar) or position and R' (spatial), and the obstacle's position."""
        if self.planar:
            return target[..., :2, 3], torch.atan2(target[..., 1, 0], target[..., 0, 0]), obstacle[..., :2]
        return target[..., :3, 3], target[..., :3, :3].mT, obstacle

    def _pose_features(self, q, T, t_pos, t_rot, o_pos):
        if self.planar:
            p = T[..., :2, 3]
            if self._yaw_line is None:
                yaw = torch.atan2(T[..., 1, 0], T[..., 0, 0])
                g = torch.cat([p - t_pos, wrap_angle(yaw - t_rot)[..., None]], -1)
                o = torch.cat([p - o_pos, wrap_angle(yaw)[..., None]], -1)
            else:  # continuous in q: no cut inside the samples' spread
                yaw0, *a = self._yaw_line
                yaw = yaw0 + q @ torch.tensor(a, dtype=q.dtype, device=q.device)
                g = torch.cat([p - t_pos, (yaw - t_rot)[..., None]], -1)
                o = torch.cat([p - o_pos, yaw[..., None]], -1)
        elif self.rotation == "matrix":
            p, R = T[..., :3, 3], T[..., :3, :3]
            eye = torch.eye(3, dtype=R.dtype, device=R.device)
            g = torch.cat([p - t_pos, (t_rot @ R - eye).flatten(-2)], -1)
            o = torch.cat([p - o_pos, (R - eye).flatten(-2)], -1)
        else:
            p, R = T[..., :3, 3], T[..., :3, :3]
            g = torch.cat([p - t_pos, rotation_log(t_rot @ R)], -1)
            o = torch.cat([p - o_pos, rotation_log(R)], -1)
        return torch.cat([g, o], -1)

    def _check_joint_state(self, q, qd):
        n = self.robot.n_joints
        for nm, v in (("q", q), ("qd", qd)):
            if not torch.is_tensor(v) or v.shape[-1:] != (n,):
                raise ValueError(f"{nm}: expected a tensor [..., {n}], got {getattr(v, 'shape', type(v))}")
        if q.shape != qd.shape:
            raise ValueError(f"qd: expected the shape of q {list(q.shape)}, got {list(qd.shape)}")

    def condition_frames(self, condition, dtype=torch.float64, device=None
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """Target poses [B, 4, 4] and obstacle positions [B, 3] of B condition indices, to pass
        to `state(..., target=, obstacle=)` when the same conditions are evaluated many times
        (a rollout)."""
        idx = torch.as_tensor(condition, dtype=torch.long).reshape(-1)
        return self._targets(idx.shape, idx, None, None, dtype, device)

    def state(self, q: torch.Tensor, qd: torch.Tensor, condition=None, *, target=None,
              obstacle=None) -> torch.Tensor:
        """x [..., dX] from q, qd [..., n]. `condition`: an index into `conditions`, a `Condition`,
        or one index per element of the first batch dimension; or pass target poses [..., 4, 4]
        and obstacle positions [..., 3] (broadcast over the batch)."""
        self._check_joint_state(q, qd)
        target, obstacle = self._targets(q.shape[:-1], condition, target, obstacle, q.dtype, q.device)
        return torch.cat([q, qd, self._features(q, self.ee_pose(q), target, obstacle)], -1)

    def state_from_pose(self, q: torch.Tensor, qd: torch.Tensor, pose: torch.Tensor, *,
                        target: torch.Tensor, obstacle: torch.Tensor) -> torch.Tensor:
        """`state` when the EE poses pose [..., 4, 4] of q are already known (the simulator's
        closed loop computes them with the step); target [..., 4, 4] and obstacle [..., 3] as
        returned by `condition_frames`. No validation: the per-step path of rollouts."""
        return torch.cat([q, qd, self._features(q, pose, target, obstacle)], -1)

    def feature_frames(self, target: torch.Tensor, obstacle: torch.Tensor) -> dict:
        """What the Warp features (dgps.task.rollout_kernels) need of target poses [B, 4, 4] and
        obstacles [B, 3]: {"planar", "target_pos" [B, 3], "target_rot_t" [B, 3, 3] (R'),
        "target_yaw" [B] (planar), "obstacle_pos" [B, 3]}; the same terms as `pose_state_fn`."""
        yaw = (self._target_terms(target, obstacle)[1] if self.planar
               else target.new_zeros(target.shape[0]))  # the planar features' only use of R
        return {"planar": self.planar, "yaw_line": self._yaw_line, "rotation": self.rotation,
                "target_pos": target[:, :3, 3].contiguous(),
                "target_rot_t": target[:, :3, :3].mT.contiguous(), "target_yaw": yaw.contiguous(),
                "obstacle_pos": obstacle.contiguous()}

    def pose_state_fn(self, target: torch.Tensor, obstacle: torch.Tensor):
        """`state_from_pose` with these target poses [B, 4, 4] and obstacles [B, 3] fixed:
        fn(q, qd, pose) -> x [B, dX], the targets' own terms (yaw, R') computed once, not at
        every step of a rollout (same numbers)."""
        terms = self._target_terms(target, obstacle)
        return lambda q, qd, pose: torch.cat([q, qd, self._pose_features(q, pose, *terms)], -1)

    def state_jacobian(self, q: torch.Tensor, qd: torch.Tensor, condition=None, *, target=None,
                       obstacle=None) -> torch.Tensor:
        """dx/d[q, qd] [..., dX, 2n] of `state` (same arguments).

        From the robot's geometric EE Jacobian (`robot.ee_jacobian`, rows v, w): positions change
        with v, yaw with w_z, and a rotation vector phi = log(R_rel) with Jl^-1(phi) w_rel, where
        R_rel = R_t' R_ee moves as dR_rel = [R_t' w]x R_rel (`so3_left_jacobian_inv`). The
        rotation rows diverge at angle pi, where the rotation vector itself jumps. With
        rotation = "matrix" the rows are vec([R_t' w_j]x R_rel) (g) and vec([w_j]x R) (o).
        """
        self._check_joint_state(q, qd)
        n = self.robot.n_joints
        target, obstacle = self._targets(q.shape[:-1], condition, target, obstacle, q.dtype, q.device)
        q = q.detach()
        Jg = self.robot.ee_jacobian(q.reshape(-1, n)).reshape(*q.shape[:-1], 6, n).to(q.dtype)
        v, w = Jg[..., :3, :], Jg[..., 3:, :]  # EE linear / angular velocity per joint [..., 3, n]
        if self.planar:  # x, y and yaw rates, identical for g and o
            rows = torch.cat([v[..., :2, :], w[..., 2:3, :]], -2)
            pose_rows = torch.cat([rows, rows], -2)
        elif self.rotation == "matrix":  # d(R_rel) = [w_rel]x R_rel per joint, entries row-major
            R = self.ee_pose(q)[..., :3, :3]
            Rt = target[..., :3, :3].mT
            w_g = Rt @ w

            def d_entries(wj, Rm):  # wj [..., 3, n], Rm [..., 3, 3] -> [..., 9, n]
                S = _skew(wj.mT)  # [..., n, 3, 3]
                return (S @ Rm[..., None, :, :]).flatten(-2).mT

            pose_rows = torch.cat([v, d_entries(w_g, Rt @ R), v, d_entries(w, R)], -2)
        else:  # d log(R_rel) = Jl^-1(phi) w_rel with w_rel = R_t' w (g) or w (o)
            f = self._features(q, self.ee_pose(q), target, obstacle)
            w_g = target[..., :3, :3].mT @ w
            pose_rows = torch.cat([v, so3_left_jacobian_inv(f[..., 3:6]) @ w_g,
                                   v, so3_left_jacobian_inv(f[..., 9:12]) @ w], -2)
        J = q.new_zeros(*q.shape[:-1], self.dX, 2 * n)
        J[..., : 2 * n, :] = torch.eye(2 * n, dtype=q.dtype, device=q.device)
        J[..., 2 * n:, :n] = pose_rows
        return J

    def initial_state(self, condition: int) -> torch.Tensor:
        """x0 [dX] of a condition (q0, zero velocity)."""
        q0 = self.conditions[condition].q0[None]
        return self.state(q0, torch.zeros_like(q0), condition)[0]
