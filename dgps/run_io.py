"""Run-directory I/O: the metrics table (CSV, one row per iteration) and atomic checkpoints."""
from __future__ import annotations

import csv
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import torch


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, fsync, then rename: never a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    import io

    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path) -> dict[str, Any]:
    return torch.load(path, map_location="cpu", weights_only=False)


class MetricsTable:
    """metrics.csv with a header fixed by the first row; rewritten atomically after every row,
    so a run killed at any point leaves a complete table of the finished iterations."""

    def __init__(self, path: Path, rows: list[dict[str, Any]] | None = None):
        self.path = Path(path)
        self.rows: list[dict[str, Any]] = list(rows or [])

    def append(self, row: dict[str, Any]) -> None:
        for k, v in row.items():
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"metrics: {k} is not finite ({v}); refusing to write it")
        self.rows.append(dict(row))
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
    with open(path, newline="") as fh:
        out = []
        for r in csv.DictReader(fh):
            row: dict[str, float | str] = {}
            for k, v in r.items():
                try:
                    row[k] = float(v)
                except (TypeError, ValueError):
                    row[k] = v
            out.append(row)
        return out
