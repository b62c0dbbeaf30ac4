"""Ctrl-C outside the training loop: one line and exit 130, never a traceback.

The loop has its own handler (`dgps.run.runner._StopFlag`: the first SIGINT stops after the current
iteration's checkpoint, a second raises KeyboardInterrupt). Around it, `dgps.train` uses this one:

- during start-up (imports, Hydra's composition, config validation) Ctrl-C is deferred: the
  handler only records it and `dgps.train` stops at the next step it controls. Raising
  KeyboardInterrupt there is unsafe: an import it breaks leaves a half-initialized extension
  module that fails later with an unrelated error, some libraries swallow it (optional imports
  under `except BaseException`), and one that escapes code run through PyRun_String makes the
  interpreter kill itself with SIGINT at exit (status -2, not 130). Validation takes seconds;
- from `raise_from_now_on` (the model build, which may compile Warp kernels for minutes) it
  raises KeyboardInterrupt as Python's own handler does, remembering that it came, so that an
  error it causes on its way out is reported as the interruption (`pressed`);
- once the run is stopping (`leave_on_next`), another Ctrl-C leaves at once: the checkpoint is
  already consistent, and only the shutdown (joining the sampling thread, closing the
  supervised worker) is left.
"""
from __future__ import annotations

import os
import shlex
import signal
from pathlib import Path

from dgps.run.run_io import load_checkpoint

__all__ = ["EXIT_INTERRUPTED", "install", "pressed", "raise_from_now_on", "leave_on_next", "message"]

# the exit status of a run stopped by Ctrl-C: 128 + SIGINT, as a shell reports it
EXIT_INTERRUPTED = 128 + int(signal.SIGINT)

_state = {"pressed": False, "defer": True}


def _handle(signum, frame) -> None:
    _state["pressed"] = True
    if not _state["defer"]:
        raise KeyboardInterrupt


def install() -> None:
    """Take SIGINT, deferring it (start-up)."""
    _state.update(pressed=False, defer=True)
    signal.signal(signal.SIGINT, _handle)


def pressed() -> bool:
    """Whether Ctrl-C came since `install`."""
    return bool(_state["pressed"])


def raise_from_now_on() -> None:
    """From here on Ctrl-C raises KeyboardInterrupt at once."""
    _state["defer"] = False


def leave_on_next() -> None:
    """The run is stopping: another Ctrl-C exits at once, status 130, without cleaning up."""
    signal.signal(signal.SIGINT, lambda signum, frame: os._exit(EXIT_INTERRUPTED))


def message(run_dir: Path) -> str:
    """'interrupted at iteration k; checkpoint in <dir>/checkpoints/last.pt; resume with: ...',
    k the iteration the checkpoint resumes at (iterations 0..k-1 are in it)."""
    last = Path(run_dir) / "checkpoints" / "last.pt"
    if not last.is_file():
        return f"interrupted before the first checkpoint; nothing to resume in {run_dir} (start the run again)"
    try:
        k = f" at iteration {int(load_checkpoint(last)['iteration'])}"
    except Exception:  # noqa: BLE001 - the line must come out whatever the file holds; resume checks it
        k = ""
    return (f"interrupted{k}; checkpoint in {last}; resume with: python -m dgps.train "
            f"resume={shlex.quote(str(run_dir))}")
