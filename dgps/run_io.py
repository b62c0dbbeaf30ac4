"""Run-directory I/O: the metrics table (CSV, one row per iteration) and atomic checkpoints.

Every file is written to a temporary file in the same folder, fsynced, then renamed over the old
one, so a run killed at any instant leaves either the previous or the new complete file (plus at
most a stale `.NAME.*.tmp`, removed by `remove_stale_temporaries` on resume). Checkpoints and
metrics refuse NaN/Inf: a non-finite metric must be turned into None (an empty cell) first
(`dgps.guards.clean_metrics`).
"""
from __future__ import annotations

import csv
import math
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

import torch


def atomic_write_bytes(path: Path, data: bytes, before_replace: Callable[[], None] | None = None) -> None:
    """Write to a temporary file in the same folder, fsync, then rename: never a half-written file.

    before_replace: called after the temporary file is complete, just before the rename (the
    crash tests kill the process there)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if before_replace is not None:
            before_replace()
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def remove_stale_temporaries(folder: Path) -> list[Path]:
    """Delete `.NAME.*.tmp` files left by a process killed mid-write; returns what was removed."""
    gone = []
    for p in Path(folder).glob(".*.tmp"):
        p.unlink(missing_ok=True)
        gone.append(p)
    return gone


def save_checkpoint(path: Path, state: dict[str, Any], before_replace: Callable[[], None] | None = None) -> None:
    """torch.save(state) atomically; refuses (NonFiniteError) a state holding NaN/Inf."""
    import io

    from dgps.guards import assert_finite

    assert_finite(state, f"checkpoint {Path(path).name}")

    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue(), before_replace)


def load_checkpoint(path: Path) -> dict[str, Any]:
    return torch.load(path, map_location="cpu", weights_only=False)


class MetricsTable:
    """metrics.csv with a header fixed by the first row; rewritten atomically after every row,
    so a run killed at any point leaves a complete table of the finished iterations.
    Values: numbers, strings, or None (an empty cell); a non-finite float is refused."""

    def __init__(self, path: Path, rows: list[dict[str, Any]] | None = None):
        self.path = Path(path)
        self.rows: list[dict[str, Any]] = list(rows or [])

    def append(self, row: dict[str, Any]) -> None:
        self.rows.append(dict(row))
        try:
            self.write()
        except BaseException:
            self.rows.pop()
            raise

    def write(self) -> None:
        """(Re)write the whole table from `rows`."""
        for k, v in (kv for r in self.rows for kv in r.items()):
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"metrics: {k} is not finite ({v}); refusing to write it")
        header: list[str] = []
        for r in self.rows:
            header += [k for k in r if k not in header]
        import io

        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=header)
        w.writeheader()
        for r in self.rows:
            w.writerow(r)
        atomic_write_bytes(self.path, buf.getvalue().encode())


def read_metrics(path: Path) -> list[dict[str, float | str]]:
    """Rows of metrics.csv; numbers as float, an empty cell (a metric that was not finite) as NaN."""
    with open(path, newline="") as fh:
        out = []
        for r in csv.DictReader(fh):
            row: dict[str, float | str] = {}
            for k, v in r.items():
                if v == "":
                    row[k] = float("nan")
                    continue
                try:
                    row[k] = float(v)
                except (TypeError, ValueError):
                    row[k] = v
            out.append(row)
        return out
