"""What the run tells the code that watches it: `RunCallback`, and `PhaseTimer`, which times the
phases of one iteration and tells the callbacks when each starts.

`dgps.run.runner.run(cfg, run_dir, callbacks=[...])` calls every callback at the points below,
in the manner of Crocoddyl's `CallbackAbstract`: subclass `RunCallback` and override the methods
you need. The crash tests stop the process at these points (tests/crash_entry.py); the
algorithm itself knows of no callback, only of the timer it is handed.
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Sequence

__all__ = ["RunCallback", "CallbackList", "PhaseTimer"]


class RunCallback:
    """The points of a run a callback is told of; every method is a no-op here."""

    def phase_started(self, name: str, k: int) -> None:
        """A timed phase of iteration k starts (the `seconds_*` names of metrics.csv). "sampling",
        "dynamics_fit" and "cost_expansion" of iteration k may start in the pipeline thread,
        during iteration k-1 (`dgps.algo.execution.OverlappedExecution`)."""

    def metrics_written(self, k: int) -> None:
        """metrics.csv got iteration k's row."""

    def checkpoint_written(self, k: int) -> None:
        """The checkpoint's temporary file is written and synced; the rename to last.pt is not done."""

    def checkpointed(self, k: int) -> None:
        """last.pt holds iteration k."""


class CallbackList(RunCallback):
    """Several callbacks told as one, each in its turn (the order given)."""

    def __init__(self, callbacks: Sequence[RunCallback] = ()):
        self.callbacks = tuple(callbacks)

    def phase_started(self, name: str, k: int) -> None:
        for cb in self.callbacks:
            cb.phase_started(name, k)

    def metrics_written(self, k: int) -> None:
        for cb in self.callbacks:
            cb.metrics_written(k)

    def checkpoint_written(self, k: int) -> None:
        for cb in self.callbacks:
            cb.checkpoint_written(k)

    def checkpointed(self, k: int) -> None:
        for cb in self.callbacks:
            cb.checkpointed(k)


@dataclass
class PhaseTimer:
    """Seconds per phase of iteration `iteration`; each phase's start is told to `callbacks`.

    Phases in `background` ran in the pipeline thread beside the previous iteration's supervised
    step and evaluation: they are reported, but not part of `total()` (that iteration's
    `background_wait` is)."""

    seconds: dict[str, float] = field(default_factory=dict)
    background: set[str] = field(default_factory=set)
    iteration: int = 0
    callbacks: Sequence[RunCallback] = ()

    @contextmanager
    def __call__(self, name: str):
        for cb in self.callbacks:
            cb.phase_started(name, self.iteration)
        t0 = time.perf_counter()
        yield
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0

    def total(self) -> float:
        """Seconds on the iteration's own critical path."""
        return sum(v for n, v in self.seconds.items() if n not in self.background)
