"""Run-directory I/O: the metrics table (CSV, one row per iteration) and its one reader (rows,
`read_metrics`, or columns, `read_metrics_columns`), atomic checkpoints, the resolved config, the
run directory's lock and the removal of a directory a failed start left empty.

Every file is written to a temporary file in the same folder, fsynced, then renamed over the old
one, so a run killed at any instant leaves either the previous or the new complete file (plus at
most a stale `.NAME.*.tmp`, removed by `remove_stale_temporaries` on resume). The temporary file
is created with mode 0o666 less the umask, as `open()` would create the file itself. Checkpoints
and metrics refuse NaN/Inf: a non-finite metric must be turned into None (an empty cell) first
(`dgps.run.finite.clean_metrics`).

One live run per directory: `lock_run_dir` holds an exclusive `flock` on `<run dir>/.lock` for the
whole run. The kernel drops the lock when the holder's last descriptor closes, so a process that
was killed never leaves a lock behind, only the (harmless) file.
"""
from __future__ import annotations

import csv
import errno
import fcntl
import io
import math
import os
import secrets
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable

if TYPE_CHECKING:
    import numpy as np

# torch is imported where checkpoints are read or written, not here: dgps.train removes the
# directory of a failed or interrupted start with this module, which must not wait for torch

LOCK_NAME = ".lock"
RESOLVED_CONFIG_NAME = "config_resolved.yaml"


def atomic_write_bytes(path: Path, data: bytes, before_replace: Callable[[], None] | None = None) -> None:
    """Write to a temporary file in the same folder, fsync, then rename: never a half-written file.

    before_replace: called after the temporary file is complete, just before the rename (the
    crash tests kill the process there)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_temporary(path)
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


def _create_temporary(path: Path) -> tuple[int, str]:
    """A new, empty `.NAME.<random>.tmp` beside `path`, opened for writing: (descriptor, its path).

    Created with mode 0o666 so that the kernel applies the umask (and a default ACL) exactly as for
    a file opened directly; tempfile.mkstemp's fixed 0o600 would make every metrics.csv and
    checkpoint private to its owner. O_EXCL: never open a file another writer has just created."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        tmp = str(path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp")
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no unused temporary name", str(path.parent))


def remove_stale_temporaries(folder: Path) -> list[Path]:
    """Delete `.NAME.*.tmp` files left by a process killed mid-write; returns what was removed."""
    gone = []
    for p in Path(folder).glob(".*.tmp"):
        p.unlink(missing_ok=True)
        gone.append(p)
    return gone


def save_checkpoint(path: Path, state: dict[str, Any], before_replace: Callable[[], None] | None = None) -> None:
    """torch.save(state) atomically; refuses (NonFiniteError) a state holding NaN/Inf."""
    # local: dgps.train imports this module at start-up (run-directory lock), before torch is needed
    from dgps.run.finite import assert_finite

    assert_finite(state, f"checkpoint {Path(path).name}")

    import torch

    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue(), before_replace)


def load_checkpoint(path: Path) -> dict[str, Any]:
    import torch  # local: as in save_checkpoint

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


def metrics_columns(rows: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """The column view of metrics rows (`read_metrics`, or rows built by hand): {name: float64
    array [n_rows]}, one entry per column of any row, in first-seen order. A cell is float(value)
    where that is a number and NaN otherwise: empty (a metric that was not finite), missing from
    its row, or text (fallback_c<i>, status_c<i>), so a text column reads as all NaN.

    The one reader behind the per-run figures (`dgps.run.run_figures`), the sweep report
    (`dgps.tools.sweep_report`) and the learning benchmark (`bench.learning`)."""
    import numpy as np  # local: dgps.train imports this module at start-up, before it needs numpy

    names: dict[str, None] = {}
    for r in rows:
        names.update(dict.fromkeys(k for k in r if k is not None))  # None: the surplus cells of a ragged row
    table = {}
    for name in names:
        col = np.full(len(rows), np.nan)
        for i, r in enumerate(rows):
            try:
                col[i] = float(r.get(name))
            except (TypeError, ValueError):  # missing (None) or text
                pass
        table[name] = col
    return table


def read_metrics_columns(path: Path) -> dict[str, np.ndarray]:
    """metrics.csv as columns: `metrics_columns(read_metrics(path))`; {} for a table without rows."""
    return metrics_columns(read_metrics(path))


def write_resolved_config(run_dir: Path, cfg) -> Path:
    """<run dir>/config_resolved.yaml: the typed config (a `dgps.config.Config`) as YAML, the file
    `dgps.eval` and `dgps.tools.sweep_report` read a run's settings from."""
    from omegaconf import OmegaConf  # local: as in save_checkpoint

    path = Path(run_dir) / RESOLVED_CONFIG_NAME
    path.write_text(OmegaConf.to_yaml(OmegaConf.structured(cfg)))
    return path


class RunDirInUse(RuntimeError):
    """Another live process holds the run directory's lock; one line, for the command line."""


class RunLock:
    """An exclusive flock on <run dir>/.lock, held until `release` (or this process ends)."""

    def __init__(self, fd: int, path: Path):
        self.fd: int | None = fd
        self.path = path

    def release(self) -> None:
        """Unlock and close (idempotent). The file stays: deleting it would let a third process
        lock a new file while a second still waits on the old one."""
        if self.fd is None:
            return
        fcntl.flock(self.fd, fcntl.LOCK_UN)
        os.close(self.fd)
        self.fd = None

    def __enter__(self) -> "RunLock":
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def lock_run_dir(run_dir: Path) -> RunLock:
    """Take <run dir>/.lock without waiting; raises RunDirInUse if a live process holds it.

    The holder's pid is written into the file, only to name it in the message. The descriptor is
    close-on-exec (Python's default), so child processes (the supervised worker) never hold it."""
    run_dir = Path(run_dir)
    path = run_dir / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise RunDirInUse(f"run error: {str(run_dir)!r} is in use by another live run (pid {holder}, lock "
                          f"{path}); wait for it to finish or choose another hydra.run.dir") from None
    except BaseException:
        os.close(fd)
        raise
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return RunLock(fd, path)


def remove_dir_holding_only(folder: Path, files: Iterable[Path]) -> bool:
    """Delete `files`, their folders inside `folder`, then `folder`, but only if `folder` holds
    nothing else at all: no other file, link or folder, even an empty one (checked first; each
    rmdir then refuses a folder something was written into meanwhile).

    For the directory a failed start leaves behind: Hydra creates it with its own files before our
    code runs. Never a recursive delete: anything not named in `files` keeps the folder.
    Returns whether the folder is gone."""
    folder = Path(os.path.abspath(folder))
    if not folder.is_dir() or folder.is_symlink():
        return False
    files = {Path(os.path.abspath(f)) for f in files}
    their_dirs = {d for f in files for d in f.parents if folder in d.parents}
    present, subdirs = set(), set()
    for root, dirnames, filenames in os.walk(folder):  # does not follow links: a linked folder counts as a file
        present |= {Path(root) / n for n in filenames}
        for n in dirnames:
            (present if (Path(root) / n).is_symlink() else subdirs).add(Path(root) / n)
    if present - files or subdirs - their_dirs:
        return False
    for f in present:
        f.unlink()
    try:
        for d in sorted(subdirs, key=lambda p: len(p.parts), reverse=True) + [folder]:
            d.rmdir()
    except OSError:
        return False
    return True
