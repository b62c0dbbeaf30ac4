"""Joining and splitting along the condition axis: what lets S runs share one sampling and one dual
solve (`dgps.algo.lockstep`).

Every per-condition object of Algorithm 1 (tensors [M, ...], `LinearGaussianPolicy` /
`LinearGaussianDynamics` / `QuadraticCost`, `SampleBatch`, `Rollouts`, the step results of
`dgps.algo.mdgps` and the dual's `DualistResult`) is a tree whose leaves have a leading condition
axis. `cat_conditions` joins S such trees (run r's conditions after run r-1's); `split_conditions`
cuts one back into S. Leaves without a condition axis: None stays None, a list (one entry per
condition: the dual's fallback / status) is joined and cut like a tensor, and a plain number (the
dual's n_passes, counted over the whole batch) is taken from the first part and copied to every
part.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import torch

from dgps.lqg.types import _Batched

__all__ = ["cat_conditions", "split_conditions"]


def cat_conditions(parts: Sequence[Any]) -> Any:
    """One tree whose condition axis holds parts[0]'s conditions, then parts[1]'s, ... (all parts of
    one structure; a None leaf must be None in every part)."""
    first = parts[0]
    if first is None:
        if any(p is not None for p in parts):
            raise ValueError("cat_conditions: a leaf is None in some parts only")
        return None
    if torch.is_tensor(first):
        return torch.cat([p.to(first.device) for p in parts], 0)
    if isinstance(first, _Batched):
        return _rebuild(first, {n: torch.cat([getattr(p, n) for p in parts], 0) for n in first._all_tensors()})
    if isinstance(first, list):
        return [v for p in parts for v in p]
    if isinstance(first, tuple):
        return tuple(cat_conditions([p[i] for p in parts]) for i in range(len(first)))
    if isinstance(first, dict):
        return {k: cat_conditions([p[k] for p in parts]) for k in first}
    if dataclasses.is_dataclass(first):
        return type(first)(**{f.name: cat_conditions([getattr(p, f.name) for p in parts])
                              for f in dataclasses.fields(first) if f.init})
    return first  # a number shared by the batch


def split_conditions(obj: Any, sizes: Sequence[int]) -> list[Any]:
    """The inverse of `cat_conditions`: S trees of sizes[r] conditions each."""
    if obj is None:
        return [None] * len(sizes)
    bounds = [0]
    for s in sizes:
        bounds.append(bounds[-1] + int(s))
    pieces = [slice(bounds[r], bounds[r + 1]) for r in range(len(sizes))]
    if torch.is_tensor(obj):
        if obj.dim() == 0 or obj.shape[0] != bounds[-1]:
            raise ValueError(f"split_conditions: a tensor of shape {list(obj.shape)} has no condition axis "
                             f"of length {bounds[-1]}")
        return [obj[p] for p in pieces]
    if isinstance(obj, _Batched):
        return [_rebuild(obj, {n: t[p] for n, t in obj._all_tensors().items()}) for p in pieces]
    if isinstance(obj, list):
        if len(obj) == 0:
            return [[] for _ in sizes]
        return [obj[p] for p in pieces]
    if isinstance(obj, tuple):
        cut = [split_conditions(v, sizes) for v in obj]
        return [tuple(c[r] for c in cut) for r in range(len(sizes))]
    if isinstance(obj, dict):
        cut = {k: split_conditions(v, sizes) for k, v in obj.items()}
        return [{k: c[r] for k, c in cut.items()} for r in range(len(sizes))]
    if dataclasses.is_dataclass(obj):
        names = [f.name for f in dataclasses.fields(obj) if f.init]
        cut = {n: split_conditions(getattr(obj, n), sizes) for n in names}
        return [type(obj)(**{n: cut[n][r] for n in names}) for r in range(len(sizes))]
    return [obj] * len(sizes)


def _rebuild(like: _Batched, tensors: dict[str, torch.Tensor]) -> _Batched:
    """An object of like's type holding `tensors` (its fields and cached factors, already checked)."""
    obj = object.__new__(type(like))
    for n, v in tensors.items():
        object.__setattr__(obj, n, v)
    return obj
