"""Reproducible random joint states for tests and benchmarks (not used by the simulator itself)."""
from __future__ import annotations

import torch

F64 = torch.float64


def interior_states(robot, B: int, seed: int = 0, torque_fraction: float = 0.6, margin: float = 0.4):
    """q, qd, tau [B, n] float64 on the CPU: q at least `margin` rad inside the joint limits, moderate
    velocities, torques within `torque_fraction` of the limit (away from the clipping kink), so that
    finite differences of `step` are smooth there."""
    g = torch.Generator().manual_seed(seed)
    n = robot.n_joints
    lo = torch.as_tensor(robot.joint_lower) + margin
    hi = torch.as_tensor(robot.joint_upper) - margin
    q = lo + (hi - lo) * torch.rand(B, n, generator=g, dtype=F64)
    qd = 0.5 * torch.randn(B, n, generator=g, dtype=F64)
    lim = torch.as_tensor(robot.torque_limit_np)
    tau = torque_fraction * lim * (2 * torch.rand(B, n, generator=g, dtype=F64) - 1)
    return q, qd, tau
