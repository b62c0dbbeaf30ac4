"""The `Robot` description shared by kinematics, physics and the task.

A `Robot` is immutable. It holds the URDF facts (tree, inertias, limits, damping, collision shapes)
and, for physics, the serial-chain parameters with fixed joints folded in, so that `physics` can
build its kernels from any serial chain of revolute joints without knowing the robot.

Frame conventions (these are the contract with `physics`):
- body i is the child link of movable joint i (plus every link rigidly attached to it by fixed
  joints); its frame is the URDF child-link frame of joint i;
- `joint_origin[i]` is the pose of body i's frame in body (i-1)'s frame at q_i = 0 (body -1 is the
  base link); at q_i the pose is `joint_origin[i] @ Rot(joint_axis[i], q_i)`;
- `body_com[i]` and `body_inertia[i]` are expressed in body i's frame (inertia about the COM);
- `ee_offset` is the pose of the end effector in the last body's frame;
- `gravity` is the world gravity vector expressed in the base frame.

Added by the loader (all with defaults, so hand-made Robots still work):
- `link_frames[link] = (body index, [4, 4] pose in that body's frame)`, body -1 = base link;
- `chain`: a pytorch-kinematics SerialChain base -> ee_link, float64 on the CPU (copies for other
  devices/dtypes are cached); `fk`, `ee_jacobian`, `link_poses`, `shape_poses` use it;
- `collision_meshes(q)` (trimesh) and `fcl_objects(q)` for drawing and distance queries.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch


@dataclass(frozen=True)
class CollisionShape:
    """A primitive collision shape attached to a link; its axis is the local z axis of `origin`."""

    link: str
    kind: str  # "cylinder" or "capsule"
    radius: float
    length: float
    origin: np.ndarray  # [4, 4] pose in the link frame


@dataclass(frozen=True, eq=False)
class Robot:
    name: str
    urdf_path: Path
    base_link: str
    ee_link: str
    joint_names: tuple[str, ...]  # movable revolute joints, base to tip
    body_names: tuple[str, ...]  # child link of each movable joint
    # serial-chain parameters, float64 numpy, n = number of movable joints
    joint_origin: np.ndarray  # [n, 4, 4]
    joint_axis: np.ndarray  # [n, 3] unit vectors in the joint frame
    body_mass: np.ndarray  # [n]
    body_com: np.ndarray  # [n, 3]
    body_inertia: np.ndarray  # [n, 3, 3]
    ee_offset: np.ndarray  # [4, 4]
    joint_lower: np.ndarray  # [n] rad
    joint_upper: np.ndarray  # [n] rad
    velocity_limit: np.ndarray  # [n] rad/s
    torque_limit_np: np.ndarray  # [n] N m
    joint_damping_np: np.ndarray  # [n] N m s / rad
    gravity: np.ndarray  # [3] m/s^2, base frame
    collision_shapes: tuple[CollisionShape, ...] = ()
    extras: dict[str, Any] = field(default_factory=dict)
    link_frames: dict[str, tuple[int, np.ndarray]] = field(default_factory=dict)
    chain: Any = field(default=None, compare=False, repr=False)
    _chain_cache: dict = field(default_factory=dict, init=False, compare=False, repr=False)

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    # ---- limits and masses as tensors -------------------------------------------------------
    @property
    def torque_limit(self) -> torch.Tensor:
        """[n] float64 CPU tensor, N m (symmetric: |tau_i| <= torque_limit[i])."""
        return torch.as_tensor(self.torque_limit_np, dtype=torch.float64).clone()

    @property
    def joint_damping(self) -> torch.Tensor:
        """[n] float64 CPU tensor, N m s / rad (viscous: tau_damp = -damping * qdot)."""
        return torch.as_tensor(self.joint_damping_np, dtype=torch.float64).clone()

    @property
    def total_mass(self) -> float:
        """Mass of the moving bodies (fixed-attached links folded in), kg."""
        return float(np.sum(self.body_mass))

    @property
    def shape_bodies(self) -> tuple[int, ...]:
        """Body index (-1 = base) carrying each collision shape."""
        return tuple(self.link_frames[s.link][0] for s in self.collision_shapes)

    @property
    def shape_offsets(self) -> np.ndarray:
        """[S, 4, 4] pose of each collision shape in its body's frame."""
        if not self.collision_shapes:
            return np.zeros((0, 4, 4))
        return np.stack([self.link_frames[s.link][1] @ s.origin for s in self.collision_shapes])

    # ---- kinematics (pytorch-kinematics) ----------------------------------------------------
    def _kin(self, q):
        from .kinematics import as_joint_batch, chain_on

        if self.chain is None:
            raise ValueError(f"robot {self.name!r} has no kinematic chain; load it with load_robot()")
        qb, lead = as_joint_batch(q, self.n_joints)
        return chain_on(self._chain_cache, self.chain, qb.device, qb.dtype), qb, lead

    def _frame_index(self, chain, names) -> torch.Tensor:
        key = ("frame_idx", tuple(names))
        if key not in self._chain_cache:
            self._chain_cache[key] = torch.tensor([chain.frame_to_idx[n] for n in names])
        return self._chain_cache[key]

    def fk(self, q) -> torch.Tensor:
        """World (base-frame) pose of the end effector: q [..., n] -> [..., 4, 4] (q's dtype/device).

        Differentiable with respect to q.
        """
        chain, qb, lead = self._kin(q)
        T = chain.forward_kinematics_tensor(qb)[chain._serial_eef_frame_idx]
        return T.reshape(*lead, 4, 4)

    def ee_jacobian(self, q) -> torch.Tensor:
        """Geometric Jacobian of the end effector in the base frame: q [..., n] -> [..., 6, n].

        Rows 0-2: linear velocity of the EE origin; rows 3-5: angular velocity.
        """
        chain, qb, lead = self._kin(q)
        J = chain.jacobian_tensor(qb)
        return J.reshape(*lead, 6, self.n_joints)

    def link_poses(self, q) -> torch.Tensor:
        """Base, body and EE frames in the base frame: q [..., n] -> [..., n + 2, 4, 4].

        Index 0 is the base link (identity), 1..n are the bodies (child links of the movable
        joints, i.e. the joint frames), n + 1 is the end effector.
        """
        chain, qb, lead = self._kin(q)
        idx = self._frame_index(chain, (self.base_link, *self.body_names, self.ee_link)).to(qb.device)
        T = chain.forward_kinematics_tensor(qb)[idx]  # [n + 2, B, 4, 4]
        return T.transpose(0, 1).reshape(*lead, self.n_joints + 2, 4, 4)

    def shape_poses(self, q) -> torch.Tensor:
        """World pose of every collision shape (axis = local z): q [..., n] -> [..., S, 4, 4]."""
        T = self.link_poses(q)  # [..., n + 2, 4, 4]
        body = torch.tensor([b + 1 for b in self.shape_bodies], dtype=torch.long, device=T.device)
        off = torch.as_tensor(self.shape_offsets, dtype=T.dtype, device=T.device)
        return T[..., body, :, :] @ off

    # ---- geometry (trimesh / python-fcl) ----------------------------------------------------
    def collision_meshes(self, q=None) -> list:
        """One trimesh per collision shape: in its body's frame when q is None, else in the
        base frame at the single configuration q [n]."""
        from .geometry import collision_meshes

        return collision_meshes(self, q)

    def fcl_objects(self, q=None) -> list:
        """One fcl.CollisionObject per collision shape, posed like `collision_meshes`."""
        from .geometry import fcl_objects

        return fcl_objects(self, q)
