"""Whether a serial chain is a planar arm, and the height of its plane (read off the model)."""
from __future__ import annotations

import math
from typing import Any

import torch


def moves_in_horizontal_plane(robot: Any) -> bool:
    """Whether the robot's end effector moves in a horizontal plane, as a planar arm's does: every
    joint axis along +-z, so the EE Jacobian's rows vz, wx, wy vanish. Read off the model (at
    q = 0 and random configurations, since one configuration can hide a tilted axis), not the
    robot's name: a URDF given by path carries no name the task could trust."""
    n = robot.n_joints
    gen = torch.Generator().manual_seed(0)
    q = torch.cat([torch.zeros(1, n, dtype=torch.float64),
                   (torch.rand(8, n, generator=gen, dtype=torch.float64) * 2 - 1) * math.pi])
    J = robot.ee_jacobian(q).to(torch.float64)
    return bool(J[:, 2:5].abs().max() < 1e-9)


def plane_height(robot: Any) -> float:
    """The height of a planar arm's plane, where its conditions' 2-D targets and obstacles lie: the
    end effector's z at q = 0 (the same at every q when the joint axes are vertical)."""
    return float(robot.fk(torch.zeros(1, robot.n_joints, dtype=torch.float64))[0, 2, 3])
