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
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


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

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)
