"""Validated, immutable linear-Gaussian objects of the LQG core (docs/design.md section 3.1).

All are batch-first: M conditions, T time steps, dX state, dU action, dZ = dX + dU.
Every field is cast to float64 unless `dtype=` is given, and put on the first field's device.
Construction validates shapes and (for covariances) symmetry and
positive definiteness, raising ValueError naming the field; internal solver code that already
guarantees this may pass `validate=False`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import torch

__all__ = ["LinearGaussianPolicy", "LinearGaussianDynamics", "QuadraticCost", "as_index"]

Index = int | slice | Sequence[int] | torch.Tensor


def _common(first: Any, dtype: torch.dtype | None) -> tuple[torch.dtype, torch.device]:
    dev = first.device if isinstance(first, torch.Tensor) else torch.device("cpu")
    return (torch.float64 if dtype is None else dtype), dev


def _tensor(x: Any, dtype: torch.dtype, device: torch.device, name: str) -> torch.Tensor:
    try:
        t = torch.as_tensor(x, dtype=dtype, device=device)
    except (TypeError, ValueError, RuntimeError) as e:
        raise ValueError(f"{name}: cannot convert to a tensor ({e})") from e
    return t


def _check_shape(t: torch.Tensor, name: str, shape: tuple[int, ...], text: str) -> None:
    if tuple(t.shape) != shape:
        raise ValueError(f"{name}: expected shape {text} = {list(shape)}, got {list(t.shape)}")


def _check_finite(t: torch.Tensor, name: str) -> None:
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: contains non-finite values")


def _sym_tol(t: torch.Tensor) -> float:
    # relative tolerance: covariances assembled as A @ A.mT are not bitwise symmetric
    return 1e-7 if t.dtype == torch.float64 else 1e-4


def _check_symmetric(t: torch.Tensor, name: str) -> None:
    scale = t.abs().amax(dim=(-2, -1), keepdim=True).clamp_min(1.0)
    if not bool(((t - t.mT).abs() <= _sym_tol(t) * scale).all()):
        raise ValueError(f"{name}: must be symmetric")


def _check_spd(t: torch.Tensor, name: str) -> torch.Tensor:
    """Returns the lower Cholesky factor; raises if any matrix is not symmetric positive definite."""
    _check_symmetric(t, name)
    chol, info = torch.linalg.cholesky_ex(t)
    if bool((info != 0).any()):
        bad = torch.nonzero(info.reshape(-1) != 0)[0].item()
        idx = list(torch.unravel_index(torch.tensor(bad), info.shape)) if info.dim() else []
        raise ValueError(f"{name}: must be symmetric positive definite (fails at index "
                         f"{[int(i) for i in idx]})")
    return chol


def as_index(idx: Index, M: int, device: torch.device) -> torch.Tensor:
    """Normalizes a condition selector (int, slice, list, bool/long tensor) to a long tensor."""
    if isinstance(idx, int):
        if not -M <= idx < M:
            raise ValueError(f"idx: {idx} out of range for M = {M}")
        return torch.tensor([idx % M], device=device)
    if isinstance(idx, slice):
        return torch.arange(M, device=device)[idx]
    t = torch.as_tensor(idx, device=device)
    if t.dtype == torch.bool:
        if t.shape != (M,):
            raise ValueError(f"idx: boolean mask must have shape [M] = [{M}], got {list(t.shape)}")
        return torch.nonzero(t).reshape(-1)
    t = t.reshape(-1).long()
    if t.numel() and (t.min() < -M or t.max() >= M):
        raise ValueError(f"idx: values out of range for M = {M}")
    return t % M


class _Batched:
    """Shared helpers: `.to`, `.select`/indexing over the condition axis."""

    _tensor_fields: tuple[str, ...] = ()
    _cached_fields: tuple[str, ...] = ()

    def _all_tensors(self) -> dict[str, torch.Tensor]:
        return {n: getattr(self, n) for n in self._tensor_fields + self._cached_fields}

    def _rebuild(self, fn) -> Any:
        vals = {n: fn(t) for n, t in self._all_tensors().items()}
        obj = object.__new__(type(self))
        for n, v in vals.items():
            object.__setattr__(obj, n, v)
        return obj

    @property
    def dtype(self) -> torch.dtype:
        return getattr(self, self._tensor_fields[0]).dtype

    @property
    def device(self) -> torch.device:
        return getattr(self, self._tensor_fields[0]).device

    @property
    def M(self) -> int:
        return getattr(self, self._tensor_fields[0]).shape[0]

    def to(self, device: Any = None, dtype: torch.dtype | None = None):
        """Copy on another device and/or floating dtype (cached factors move along)."""
        return self._rebuild(lambda t: t.to(device=device, dtype=dtype))

    def select(self, idx: Index):
        """Subset of conditions (keeps the leading M axis; an int gives M = 1)."""
        i = as_index(idx, self.M, self.device)
        return self._rebuild(lambda t: t.index_select(0, i))

    def __getitem__(self, idx: Index):
        return self.select(idx)

    def __len__(self) -> int:
        return self.M


@dataclass(frozen=True, eq=False, init=False)
class LinearGaussianPolicy(_Batched):
    """TVLG policy p(u_t | x_t) = N(K_t x_t + k_t, cov_t).

    K [M, T, dU, dX], k [M, T, dU], cov [M, T, dU, dU] (SPD).
    Cached: chol [M, T, dU, dU] (lower), inv_cov [M, T, dU, dU] (precision), logdet [M, T].
    """

    K: torch.Tensor
    k: torch.Tensor
    cov: torch.Tensor
    chol: torch.Tensor = field(repr=False)
    inv_cov: torch.Tensor = field(repr=False)
    logdet: torch.Tensor = field(repr=False)

    _tensor_fields = ("K", "k", "cov")
    _cached_fields = ("chol", "inv_cov", "logdet")

    def __init__(self, K: Any, k: Any, cov: Any, *, validate: bool = True,
                 dtype: torch.dtype | None = None,
                 chol: torch.Tensor | None = None, inv_cov: torch.Tensor | None = None):
        dtype, dev = _common(K, dtype)
        K = _tensor(K, dtype, dev, "K")
        k = _tensor(k, dtype, dev, "k")
        cov = _tensor(cov, dtype, dev, "cov")
        if validate:
            if K.dim() != 4:
                raise ValueError(f"K: expected shape [M, T, dU, dX], got {list(K.shape)}")
            M, T, dU, dX = K.shape
            _check_shape(k, "k", (M, T, dU), "[M, T, dU]")
            _check_shape(cov, "cov", (M, T, dU, dU), "[M, T, dU, dU]")
            for n, t in (("K", K), ("k", k), ("cov", cov)):
                _check_finite(t, n)
            chol = _check_spd(cov, "cov")
        elif chol is None:
            chol = torch.linalg.cholesky_ex(cov)[0]
        if inv_cov is None:
            inv_cov = torch.cholesky_inverse(chol)
        logdet = 2.0 * torch.diagonal(chol, dim1=-2, dim2=-1).log().sum(-1)
        for n, v in (("K", K), ("k", k), ("cov", cov), ("chol", chol), ("inv_cov", inv_cov),
                     ("logdet", logdet)):
            object.__setattr__(self, n, v)

    @property
    def T(self) -> int:
        return self.K.shape[1]

    @property
    def dU(self) -> int:
        return self.K.shape[2]

    @property
    def dX(self) -> int:
        return self.K.shape[3]

    def where(self, keep: torch.Tensor, other: "LinearGaussianPolicy") -> "LinearGaussianPolicy":
        """This policy on the conditions where keep [M] (bool) is True, `other` on the rest."""
        if bool(keep.all()):
            return self
        sel = keep.to(self.K.device)
        pick = lambda a, b: torch.where(sel.view(-1, *([1] * (a.dim() - 1))), a, b.to(a))  # noqa: E731
        return LinearGaussianPolicy(pick(self.K, other.K), pick(self.k, other.k), pick(self.cov, other.cov))


@dataclass(frozen=True, eq=False, init=False)
class LinearGaussianDynamics(_Batched):
    """Linear-Gaussian dynamics p(x_{t+1} | x_t, u_t) = N(F_t z_t + f_t, cov_t), x_0 ~ N(x0_mean, x0_cov).

    F [M, T, dX, dX+dU] (F_t maps z_t = [x_t; u_t] to x_{t+1}; the last entry is unused by the
    forward pass but kept for shape regularity), f [M, T, dX], cov [M, T, dX, dX] (SPD),
    x0_mean [M, dX], x0_cov [M, dX, dX] (SPD).
    """

    F: torch.Tensor
    f: torch.Tensor
    cov: torch.Tensor
    x0_mean: torch.Tensor
    x0_cov: torch.Tensor

    _tensor_fields = ("F", "f", "cov", "x0_mean", "x0_cov")

    def __init__(self, F: Any, f: Any, cov: Any, x0_mean: Any, x0_cov: Any, *,
                 validate: bool = True, dtype: torch.dtype | None = None):
        dtype, dev = _common(F, dtype)
        vals = {n: _tensor(v, dtype, dev, n) for n, v in
                (("F", F), ("f", f), ("cov", cov), ("x0_mean", x0_mean), ("x0_cov", x0_cov))}
        if validate:
            F = vals["F"]
            if F.dim() != 4 or F.shape[3] <= F.shape[2]:
                raise ValueError(f"F: expected shape [M, T, dX, dX+dU] with dU >= 1, got "
                                 f"{list(F.shape)}")
            M, T, dX, _ = F.shape
            _check_shape(vals["f"], "f", (M, T, dX), "[M, T, dX]")
            _check_shape(vals["cov"], "cov", (M, T, dX, dX), "[M, T, dX, dX]")
            _check_shape(vals["x0_mean"], "x0_mean", (M, dX), "[M, dX]")
            _check_shape(vals["x0_cov"], "x0_cov", (M, dX, dX), "[M, dX, dX]")
            for n, t in vals.items():
                _check_finite(t, n)
            _check_spd(vals["cov"], "cov")
            _check_spd(vals["x0_cov"], "x0_cov")
        for n, v in vals.items():
            object.__setattr__(self, n, v)

    @property
    def T(self) -> int:
        return self.F.shape[1]

    @property
    def dX(self) -> int:
        return self.F.shape[2]

    @property
    def dU(self) -> int:
        return self.F.shape[3] - self.F.shape[2]

    @property
    def dZ(self) -> int:
        return self.F.shape[3]


@dataclass(frozen=True, eq=False, init=False)
class QuadraticCost(_Batched):
    """Quadratic cost expansion l_t(z) ~ 0.5 z' L_t z + z' l_t + c_t.

    L [M, T, dZ, dZ] (symmetric; need not be PSD), l [M, T, dZ], c [M, T].
    The split dZ = dX + dU is not stored; `dX`/`dU` are known only when `dU` is given.
    """

    L: torch.Tensor
    l: torch.Tensor
    c: torch.Tensor

    _tensor_fields = ("L", "l", "c")

    def __init__(self, L: Any, l: Any, c: Any = None, *, validate: bool = True,
                 dtype: torch.dtype | None = None):
        dtype, dev = _common(L, dtype)
        L = _tensor(L, dtype, dev, "L")
        l = _tensor(l, dtype, dev, "l")
        if c is None:
            c = torch.zeros(L.shape[:2], dtype=dtype, device=dev)
        c = _tensor(c, dtype, dev, "c")
        if validate:
            if L.dim() != 4 or L.shape[2] != L.shape[3]:
                raise ValueError(f"L: expected shape [M, T, dZ, dZ], got {list(L.shape)}")
            M, T, dZ, _ = L.shape
            _check_shape(l, "l", (M, T, dZ), "[M, T, dZ]")
            _check_shape(c, "c", (M, T), "[M, T]")
            for n, t in (("L", L), ("l", l), ("c", c)):
                _check_finite(t, n)
            _check_symmetric(L, "L")
        for n, v in (("L", L), ("l", l), ("c", c)):
            object.__setattr__(self, n, v)

    @property
    def T(self) -> int:
        return self.L.shape[1]

    @property
    def dZ(self) -> int:
        return self.L.shape[2]
