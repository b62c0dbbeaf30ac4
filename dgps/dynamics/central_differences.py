"""Central finite differences, the one implementation the package, its tests and the benchmarks share.

`central_jacobian(fn, x, eps)` is d fn / d x by the stencil (fn(x + eps e_i) - fn(x - eps e_i)) / (2 eps),
one column per entry of x's last dimension, in x's dtype (use float64: the truncation error is
O(eps^2) and the round-off O(machine eps / eps), about 1e-10 relative at eps = 1e-6 in float64).
`step_jacobians(step, q, qd, tau, eps)` is the same for a simulator step [q; qd] -> [q'; qd'],
all 2 * 3n perturbations in one batched call (`dgps.dynamics.numdiff`, `bench.physics`).
"""
from __future__ import annotations

from typing import Callable

import torch

__all__ = ["DEFAULT_EPS", "central_jacobian", "step_jacobians"]

DEFAULT_EPS = 1e-6


def central_jacobian(fn: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, eps: float = DEFAULT_EPS,
                     batched: bool = False) -> torch.Tensor:
    """The Jacobian of `fn` at `x` [*lead, m] by central differences of step `eps`: [*out, m].

    batched=False: fn is called 2m times, on x + eps e_i and x - eps e_i (same shape as x), and
    returns [*out] each time (any shape: a scalar per point, a vector per batch row, ...).
    batched=True: x is [B, m] and fn is called once, on the [B * 2m, m] stack of every point's
    perturbations (point b's rows b * 2m .. b * 2m + 2m - 1: the m "+" ones, then the m "-" ones),
    and returns [B * 2m, *o]; the result is [B, *o, m].
    """
    if not eps > 0:
        raise ValueError(f"eps: must be > 0, got {eps}")
    m = x.shape[-1]
    eye = torch.eye(m, dtype=x.dtype, device=x.device)
    if not batched:
        cols = [(fn(x + eps * eye[i]) - fn(x - eps * eye[i])) / (2 * eps) for i in range(m)]
        return torch.stack(cols, -1)
    if x.dim() != 2:
        raise ValueError(f"batched=True: x must be [B, m], got shape {tuple(x.shape)}")
    B = x.shape[0]
    pert = eps * eye
    zz = torch.cat([x[:, None] + pert, x[:, None] - pert], 1).reshape(B * 2 * m, m)
    out = fn(zz)
    out = out.reshape(B, 2, m, *out.shape[1:])
    return ((out[:, 0] - out[:, 1]) / (2 * eps)).movedim(1, -1)


def step_jacobians(step: Callable, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                   eps: float = DEFAULT_EPS) -> tuple[torch.Tensor, torch.Tensor]:
    """A [B, 2n, 2n] = d[q'; qd'] / d[q; qd] and B [B, 2n, n] = d[q'; qd'] / d tau of
    `step(q, qd, tau) -> (q', qd')` ([B, n] each), by central differences of step `eps`, all
    perturbations in one call of `step` (`ArmDynamics.step`: one Warp launch)."""
    n = q.shape[1]

    def f(z: torch.Tensor) -> torch.Tensor:
        return torch.cat(step(z[:, :n].contiguous(), z[:, n:2 * n].contiguous(), z[:, 2 * n:].contiguous()), 1)

    J = central_jacobian(f, torch.cat([q, qd, tau], 1), eps, batched=True)  # [B, 2n, 3n]
    return J[:, :, : 2 * n], J[:, :, 2 * n:]
