"""The initial local controller: a PD-style TVLG with wide noise, either holding the initial joints
(ours) or the authors' init_pd (docs/authors_scenario.md 2.3), chosen by `task.init.setpoint`."""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from dgps.lqg import LinearGaussianPolicy

if TYPE_CHECKING:  # annotations only
    from dgps.config import InitConfig


def _pd_gains(M: int, T: int, n: int, dX: int, kp: float, kd: float) -> torch.Tensor:
    """K [M, T, n, dX] float64 = [-kp I, -kd I, 0] on the state [q, qd, task features]."""
    K = torch.zeros(M, T, n, dX, dtype=torch.float64)
    eye = torch.eye(n, dtype=torch.float64)
    K[:, :, :, :n] = -kp * eye
    K[:, :, :, n:2 * n] = -kd * eye
    return K


def _constant_cov(M: int, T: int, n: int, variance: float) -> torch.Tensor:
    """variance * I [M, T, n, n] float64."""
    return variance * torch.eye(n, dtype=torch.float64).expand(M, T, n, n).clone()


def init_pd_policy(q0: torch.Tensor, T: int, dX: int, kp: float, kd: float, variance: float,
                   hold_torque: torch.Tensor | None = None) -> LinearGaussianPolicy:
    """u = kp (q0 - q) - kd qd + hold_torque, covariance variance * I, for every t.

    q0 [M, n] initial joints (the state starts with q, then qd); hold_torque [M, n] (e.g. gravity
    compensation at q0 for arm7, zero for planar3). Returns a policy [M, T, n, dX].
    """
    M, n = q0.shape
    K = _pd_gains(M, T, n, dX, kp, kd)
    k = (kp * q0.to(torch.float64))[:, None, :].expand(M, T, n).clone()
    if hold_torque is not None:
        k = k + hold_torque.to(torch.float64)[:, None, :]
    return LinearGaussianPolicy(K, k, _constant_cov(M, T, n, variance))


def authors_pd_policy(q0: torch.Tensor, T: int, dX: int, kp: float, kd: float, variance: float
                      ) -> LinearGaussianPolicy:
    """The authors' init_pd with state_to_pd 'joints' (robolearn lin_gauss_init.py l. 120-165, b22baeb):
    K = [-kp I, -kd I, 0] and k = 2 K x0, x0 the start at rest (qd0 = 0), so
    u = -kp (q + 2 q0) - kd qd: a set point of -2 q0, not q0, and no gravity hold. Covariance
    variance * I for every t. q0 [M, n] -> a policy [M, T, n, dX]."""
    M, n = q0.shape
    K = _pd_gains(M, T, n, dX, kp, kd)
    k = (-2.0 * kp * q0.to(torch.float64))[:, None, :].expand(M, T, n).clone()  # 2 K x0 with qd0 = 0
    return LinearGaussianPolicy(K, k, _constant_cov(M, T, n, variance))


def initial_controller(init: InitConfig, q0: torch.Tensor, T: int, dX: int,
                       hold_torque: torch.Tensor | None = None) -> LinearGaussianPolicy:
    """Step 1's p_i of `task.init`: setpoint "q0" (`init_pd_policy`, holding q0 with hold_torque)
    or "authors" (`authors_pd_policy`, hold_torque unused). q0 [M, n] -> a policy [M, T, n, dX]."""
    if init.setpoint == "authors":
        return authors_pd_policy(q0, T, dX, init.kp, init.kd, init.variance)
    if init.setpoint != "q0":
        raise ValueError(f"init.setpoint: expected q0 or authors, got {init.setpoint!r}")
    return init_pd_policy(q0, T, dX, init.kp, init.kd, init.variance, hold_torque=hold_torque)
