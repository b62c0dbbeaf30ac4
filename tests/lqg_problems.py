"""Reproducible random well-posed LQG problems for the tests and bench/lqg.

Generator (all float64, seeded by a torch.Generator):
- dynamics: x_{t+1} = A_t x + B_t u + f_t + w with A_t = A + 0.01 * noise_t, where A is a random
  orthogonal matrix times 0.95 (spectral radius 0.95, stable), B_t Gaussian / sqrt(dX);
  W_t = 0.01 (I + G G'/dX); x0 ~ N(N(0, I), 0.1 I);
- cost (times `cost_scale`): L_t = blockdiag(Q_t, R_t) with Q_t = G G'/dZ + 0.1 I (PSD),
  R_t = 0.1 I + 0.01 G G'
  (PD), l_t Gaussian, c_t = 0 (convex, so every eta >= 0 gives a positive-definite Q_uu);
- prior: K_t ~ 0.1 N(0, 1), k_t ~ N(0, 1), cov_t = 0.5 (I + G G'/dU);
- good / bad: the prior with K perturbed by `good_shift` / `bad_shift` times N(0, 0.1) and k by
  `good_shift` / `bad_shift` times N(0, 1), covariance `ref_var` I (fixed, as the authors'
  open-loop fits).
"""
from __future__ import annotations

import torch

from dgps.lqg.types import LinearGaussianDynamics, LinearGaussianPolicy, QuadraticCost

__all__ = ["random_problem"]


def _spd(g: torch.Generator, shape: tuple[int, ...], scale: float, ridge: float) -> torch.Tensor:
    n = shape[-1]
    G = torch.randn(*shape, generator=g, dtype=torch.float64)
    return scale * G @ G.mT / n + ridge * torch.eye(n, dtype=torch.float64)


def random_problem(M: int = 4, T: int = 50, dX: int = 4, dU: int = 2, seed: int = 0,
                   good_shift: float = 0.5, bad_shift: float = 1.0, cost_scale: float = 1.0,
                   ref_var: float = 1.0,
                   time_invariant: bool = False):
    """Returns (dynamics, cost, prior, good, bad), each batched over M conditions."""
    g = torch.Generator().manual_seed(seed)
    dZ = dX + dU
    Qo, _ = torch.linalg.qr(torch.randn(M, dX, dX, generator=g, dtype=torch.float64))
    A = 0.95 * Qo.unsqueeze(1).expand(M, T, dX, dX)
    B = torch.randn(M, 1, dX, dU, generator=g, dtype=torch.float64).expand(M, T, dX, dU) / dX**0.5
    if not time_invariant:
        A = A + 0.01 * torch.randn(M, T, dX, dX, generator=g, dtype=torch.float64)
        B = B + 0.01 * torch.randn(M, T, dX, dU, generator=g, dtype=torch.float64)
    F = torch.cat([A, B], -1)
    f = 0.1 * torch.randn(M, 1 if time_invariant else T, dX, generator=g,
                          dtype=torch.float64).expand(M, T, dX)
    W = _spd(g, (M, 1 if time_invariant else T, dX, dX), 0.01, 0.01).expand(M, T, dX, dX)
    x0 = torch.randn(M, dX, generator=g, dtype=torch.float64)
    dyn = LinearGaussianDynamics(F, f, W, x0, 0.1 * torch.eye(dX, dtype=torch.float64).repeat(M, 1, 1))

    tT = 1 if time_invariant else T
    Qx = _spd(g, (M, tT, dX, dX), 1.0, 0.1)
    Ru = _spd(g, (M, tT, dU, dU), 0.01, 0.1)
    L = torch.zeros(M, tT, dZ, dZ, dtype=torch.float64)
    L[..., :dX, :dX] = Qx
    L[..., dX:, dX:] = Ru
    l = torch.randn(M, tT, dZ, generator=g, dtype=torch.float64)
    cost = QuadraticCost(cost_scale * L.expand(M, T, dZ, dZ), cost_scale * l.expand(M, T, dZ),
                         torch.zeros(M, T))

    K = 0.1 * torch.randn(M, T, dU, dX, generator=g, dtype=torch.float64)
    k = torch.randn(M, T, dU, generator=g, dtype=torch.float64)
    prior = LinearGaussianPolicy(K, k, _spd(g, (M, T, dU, dU), 0.5, 0.5))

    def shifted(s: float) -> LinearGaussianPolicy:
        dK = 0.1 * s * torch.randn(M, T, dU, dX, generator=g, dtype=torch.float64)
        dk = s * torch.randn(M, T, dU, generator=g, dtype=torch.float64)
        return LinearGaussianPolicy(K + dK, k + dk,
                                    ref_var * torch.eye(dU, dtype=torch.float64).expand(M, T, dU, dU))

    return dyn, cost, prior, shifted(good_shift), shifted(bad_shift)
