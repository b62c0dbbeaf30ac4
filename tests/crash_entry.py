"""Fault injection for the crash-safety tests: `python -m tests.crash_entry <dgps.train arguments>`.

With the environment variable DGPS_TEST_KILL_AT="iteration=1,phase=dual_solve" the process sends
itself SIGKILL when the loop reaches that point of that iteration (0-based, as the `iteration`
metric). Points: the loop's phase names ("sampling", "dynamics_fit", "cost_expansion",
"pbar_fit", "good_bad", "step_size", "dual_solve", "supervised", "evaluation", "logging"), reached
at the start of the phase, plus "metrics_write" (after metrics.csv got the row), "checkpoint_write"
(the checkpoint's temporary file is written and synced, the rename to last.pt not yet done) and
"checkpointed" (after the rename). ",step=S" moves the kill inside the phase, to control step S
of the rollout running in it (sampling or evaluation: truly mid-sampling). An optional
",signal=TERM" (or INT) sends that signal instead, to test the graceful stop.

The kill is a `dgps.run.runner.RunObserver` (`KillObserver`) passed to `dgps.run.runner.run`; then this
runs `dgps.train`'s command line as `python -m dgps.train` does. Production code holds no test hook.
"""
from __future__ import annotations

import functools
import os
import signal
import threading

from dgps.run.runner import RunObserver

KILL_ENV = "DGPS_TEST_KILL_AT"


def parse_kill_spec(spec: str) -> dict[str, str]:
    """'iteration=K,phase=NAME[,step=S][,signal=KILL|TERM|INT]' -> its fields (ValueError if malformed)."""
    out = {}
    for part in spec.split(","):
        if "=" not in part:
            raise ValueError(f"{KILL_ENV}: expected 'iteration=K,phase=NAME[,signal=KILL|TERM|INT]', got {spec!r}")
        k, v = part.split("=", 1)
        out[k.strip()] = v.strip()
    if "iteration" not in out or "phase" not in out:
        raise ValueError(f"{KILL_ENV}: needs iteration= and phase=, got {spec!r}")
    return out


class KillObserver(RunObserver):
    """Sends this process a signal (SIGKILL by default) once, at the point `spec` names."""

    def __init__(self, spec: str, kill=None):
        self.h = parse_kill_spec(spec)
        self.fired = False
        self._kill = kill or (lambda sig: os.kill(os.getpid(), sig))
        # the point each thread last reached: the pipeline thread samples the next iteration
        # while the main thread is in the supervised step
        self._where = threading.local()

    def _fire(self) -> None:
        self.fired = True
        self._kill(getattr(signal, "SIG" + self.h.get("signal", "KILL").upper()))

    def _at(self, point: str, k: int) -> None:
        h = self.h
        if not self.fired and "step" not in h and h["phase"] == point and int(h["iteration"]) == int(k):
            self._fire()

    def phase_started(self, name: str, k: int) -> None:
        self._where.iteration, self._where.phase = int(k), name
        self._at(name, k)

    def step(self, t: int) -> None:
        h = self.h
        it, phase = getattr(self._where, "iteration", None), getattr(self._where, "phase", None)
        if "step" not in h or self.fired or h["phase"] != phase or it is None \
                or int(h["iteration"]) != it or int(h["step"]) != t:
            return
        self._fire()

    def metrics_written(self, k: int) -> None:
        self._at("metrics_write", k)

    def checkpoint_written(self, k: int) -> None:
        self._at("checkpoint_write", k)

    def checkpointed(self, k: int) -> None:
        self._at("checkpointed", k)


def main() -> None:
    import dgps.run.runner
    import dgps.train

    spec = os.environ.get(KILL_ENV)
    if spec:
        dgps.run.runner.run = functools.partial(dgps.run.runner.run, observer=KillObserver(spec))
    dgps.train.cli()


if __name__ == "__main__":
    main()
