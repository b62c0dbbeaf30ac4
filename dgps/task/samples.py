"""A batch of sampled trajectories: the input of every fit in Algorithm 1 (steps 4-6 and 9).

M conditions, N samples per condition, T time steps, dX state, dU action.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

__all__ = ["SampleBatch"]


@dataclass(frozen=True, eq=False)
class SampleBatch:
    """Sampled trajectories.

    x [M, N, T, dX] states, u [M, N, T, dU] actions, cost [M, N, T] per-step costs,
    valid [M, N] bool (False for a rollout that went non-finite; such samples are excluded
    from every fit). `valid=None` means all True. Tensors keep their own dtype and device
    (fits convert to float64 themselves).
    """

    x: torch.Tensor
    u: torch.Tensor
    cost: torch.Tensor
    valid: torch.Tensor | None = None

    def __post_init__(self) -> None:
        x, u, cost = (torch.as_tensor(v) for v in (self.x, self.u, self.cost))
        if x.dim() != 4:
            raise ValueError(f"x: expected shape [M, N, T, dX], got {list(x.shape)}")
        M, N, T, _ = x.shape
        if u.dim() != 4 or tuple(u.shape[:3]) != (M, N, T):
            raise ValueError(f"u: expected shape [M, N, T, dU] = [{M}, {N}, {T}, dU], got "
                             f"{list(u.shape)}")
        if tuple(cost.shape) != (M, N, T):
            raise ValueError(f"cost: expected shape [M, N, T] = [{M}, {N}, {T}], got "
                             f"{list(cost.shape)}")
        if N < 1 or T < 1:
            raise ValueError(f"x: need N >= 1 samples and T >= 1 steps, got N = {N}, T = {T}")
        valid = self.valid
        if valid is None:
            valid = torch.ones(M, N, dtype=torch.bool, device=x.device)
        valid = torch.as_tensor(valid, device=x.device)
        if valid.dtype != torch.bool or tuple(valid.shape) != (M, N):
            raise ValueError(f"valid: expected a bool tensor of shape [M, N] = [{M}, {N}], got "
                             f"{valid.dtype} {list(valid.shape)}")
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "u", u.to(x.device))
        object.__setattr__(self, "cost", cost.to(x.device))
        object.__setattr__(self, "valid", valid)

    @property
    def M(self) -> int:
        return self.x.shape[0]

    @property
    def N(self) -> int:
        return self.x.shape[1]

    @property
    def T(self) -> int:
        return self.x.shape[2]

    @property
    def dX(self) -> int:
        return self.x.shape[3]

    @property
    def dU(self) -> int:
        return self.u.shape[3]

    @property
    def device(self) -> torch.device:
        return self.x.device

    def usable(self) -> torch.Tensor:
        """[M, N] bool: `valid` and every state, action and cost finite."""
        fin = (torch.isfinite(self.x).flatten(2).all(-1) & torch.isfinite(self.u).flatten(2).all(-1)
               & torch.isfinite(self.cost).all(-1))
        return self.valid & fin

    def total_cost(self) -> torch.Tensor:
        """[M, N] sum of the per-step costs over the horizon."""
        return self.cost.sum(-1)

    def to(self, device: Any = None, dtype: torch.dtype | None = None) -> "SampleBatch":
        """Copy on another device and/or floating dtype (valid stays bool)."""
        return SampleBatch(self.x.to(device=device, dtype=dtype), self.u.to(device=device, dtype=dtype),
                           self.cost.to(device=device, dtype=dtype), self.valid.to(device=device))

    def select(self, idx: torch.Tensor) -> "SampleBatch":
        """Subset of samples per condition: idx [M, n] long -> SampleBatch with N = n."""
        idx = torch.as_tensor(idx, device=self.device).long()
        if idx.dim() != 2 or idx.shape[0] != self.M:
            raise ValueError(f"idx: expected shape [M, n] = [{self.M}, n], got {list(idx.shape)}")
        if idx.numel() and (idx.min() < 0 or idx.max() >= self.N):
            raise ValueError(f"idx: values must lie in [0, N) = [0, {self.N})")
        M, n = idx.shape

        def take(t: torch.Tensor) -> torch.Tensor:
            j = idx.reshape(M, n, *([1] * (t.dim() - 2))).expand(M, n, *t.shape[2:])
            return torch.gather(t, 1, j)

        return SampleBatch(take(self.x), take(self.u), take(self.cost), take(self.valid))
