"""Numerical guards of the training loop.

- `find_nonfinite(obj)`: paths of every NaN/Inf inside nested dicts/lists/tensors/floats, so a
  checkpoint or a network is refused *before* it is written (`NonFiniteError` names the path).
- `clean_metrics(row)`: non-finite float metrics become None (an empty CSV cell), never NaN.

The crash tests' fault injection is `tests/crash_entry.py` (a `dgps.run.callbacks.RunCallback`).
"""
from __future__ import annotations

import math
from typing import Any

import torch


class NonFiniteError(RuntimeError):
    """A NaN or Inf was about to reach the network, a checkpoint or the metrics."""


def find_nonfinite(obj: Any, path: str = "", limit: int = 10) -> list[str]:
    """Paths ('a.b[2]') of non-finite floating tensors/floats inside obj (at most `limit`)."""
    out: list[str] = []

    def walk(o: Any, p: str) -> None:
        if len(out) >= limit:
            return
        if torch.is_tensor(o):
            if (o.is_floating_point() or o.is_complex()) and not bool(torch.isfinite(o).all()):
                out.append(p or "<tensor>")
        elif isinstance(o, float):
            if not math.isfinite(o):
                out.append(p or "<float>")
        elif isinstance(o, dict):
            for k, v in o.items():
                walk(v, f"{p}.{k}" if p else str(k))
        elif isinstance(o, (list, tuple)):
            for i, v in enumerate(o):
                walk(v, f"{p}[{i}]")

    walk(obj, path)
    return out


def assert_finite(obj: Any, what: str) -> None:
    """Raise NonFiniteError naming `what` and the first offending entries."""
    bad = find_nonfinite(obj)
    if bad:
        raise NonFiniteError(f"{what}: non-finite values at {', '.join(bad)}")


def clean_metrics(row: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """Row with non-finite floats replaced by None (written as an empty cell); also their names."""
    clean, bad = {}, []
    for k, v in row.items():
        if isinstance(v, float) and not math.isfinite(v):
            clean[k] = None
            bad.append(k)
        else:
            clean[k] = v
    return clean, bad
