"""The initial local controller: a PD-style TVLG that holds the initial joints, with wide noise."""
from __future__ import annotations

import torch

from dgps.lqg import LinearGaussianPolicy


def init_pd_policy(q0: torch.Tensor, T: int, dX: int, kp: float, kd: float, variance: float,
                   hold_torque: torch.Tensor | None = None) -> LinearGaussianPolicy:
    """u = kp (q0 - q) - kd qd + hold_torque, covariance variance * I, for every t.

    q0 [M, n] initial joints (the state starts with q, then qd); hold_torque [M, n] (e.g. gravity
    compensation at q0 for arm7, zero for planar3). Returns a policy [M, T, n, dX].
    """
    M, n = q0.shape
    dt = torch.float64
    K = torch.zeros(M, T, n, dX, dtype=dt)
    eye = torch.eye(n, dtype=dt)
    K[:, :, :, :n] = -kp * eye
    K[:, :, :, n:2 * n] = -kd * eye
    k = (kp * q0.to(dt))[:, None, :].expand(M, T, n).clone()
    if hold_torque is not None:
        k = k + hold_torque.to(dt)[:, None, :]
    cov = variance * eye.expand(M, T, n, n).clone()
    return LinearGaussianPolicy(K, k, cov)
