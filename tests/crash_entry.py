"""Fault injection for the crash-safety tests: `python -m tests.crash_entry <dgps.train arguments>`.

With the environment variable DGPS_TEST_KILL_AT="iteration=1,phase=dual_solve" the process sends
itself SIGKILL when the loop reaches that point of that iteration (0-based, as the `iteration`
metric). Points: the loop's phase names ("sampling", "dynamics_fit", "cost_expansion",
"pbar_fit", "good_bad", "step_size", "dual_solve", "supervised", "evaluation", "logging"), reached
at the start of the phase, plus "metrics_write" (after metrics.csv got the row), "checkpoint_write"
(the checkpoint's temporary file is written and synced, the rename to last.pt not yet done) and
"checkpointed" (after the rename). ",after=rollout" moves the kill inside the phase, to the moment
its rollout has been computed and its samples are not yet returned (sampling or evaluation: truly
mid-sampling). An optional ",signal=TERM" (or INT) sends that signal instead, to test the graceful
stop.

The kill is a `dgps.run.callbacks.RunCallback` (`KillCallback`) passed to `dgps.run.runner.run`,
and, for ",after=rollout", a wrapper of the run's rollout engine (`KillingRollouts` around
`comp.accel.rollouts`, which `dgps.run.accel` builds from `dgps.task.rollouts.ENGINES`); then
this runs `dgps.train`'s command line as `python -m dgps.train` does. Production code holds
no test hook.
"""
from __future__ import annotations

import functools
import os
import signal
import threading

from dgps.run.callbacks import RunCallback

KILL_ENV = "DGPS_TEST_KILL_AT"
AFTER = ("rollout",)  # the points inside a phase (after=...)


def parse_kill_spec(spec: str) -> dict[str, str]:
    """'iteration=K,phase=NAME[,after=rollout][,signal=KILL|TERM|INT]' -> its fields (ValueError if malformed)."""
    out = {}
    for part in spec.split(","):
        if "=" not in part:
            raise ValueError(f"{KILL_ENV}: expected 'iteration=K,phase=NAME[,after=rollout][,signal=KILL|TERM|INT]', "
                             f"got {spec!r}")
        k, v = part.split("=", 1)
        out[k.strip()] = v.strip()
    if "iteration" not in out or "phase" not in out:
        raise ValueError(f"{KILL_ENV}: needs iteration= and phase=, got {spec!r}")
    if "after" in out and out["after"] not in AFTER:
        raise ValueError(f"{KILL_ENV}: after= takes {', '.join(AFTER)}, got {spec!r}")
    return out


class KillCallback(RunCallback):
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
        if not self.fired and "after" not in h and h["phase"] == point and int(h["iteration"]) == int(k):
            self._fire()

    def phase_started(self, name: str, k: int) -> None:
        self._where.iteration, self._where.phase = int(k), name
        self._at(name, k)

    def rollout_done(self) -> None:
        """A rollout finished in this thread (`KillingRollouts`): the point after=rollout of its phase."""
        h = self.h
        it, phase = getattr(self._where, "iteration", None), getattr(self._where, "phase", None)
        if h.get("after") != "rollout" or self.fired or h["phase"] != phase or it is None \
                or int(h["iteration"]) != it:
            return
        self._fire()

    def metrics_written(self, k: int) -> None:
        self._at("metrics_write", k)

    def checkpoint_written(self, k: int) -> None:
        self._at("checkpoint_write", k)

    def checkpointed(self, k: int) -> None:
        self._at("checkpointed", k)


class KillingRollouts:
    """A `dgps.task.rollouts.RolloutEngine` that runs `engine` and tells `killer` once each rollout
    is computed, before its result goes back to the sampling code."""

    def __init__(self, engine, killer: KillCallback):
        self.engine, self.killer = engine, killer
        self.name = engine.name  # `Accel.warp_fk` reads it

    def _done(self, ro):
        self.killer.rollout_done()
        return ro

    def linear_gaussian(self, *args, **kwargs):
        return self._done(self.engine.linear_gaussian(*args, **kwargs))

    def controlled(self, *args, **kwargs):
        return self._done(self.engine.controlled(*args, **kwargs))

    def network(self, *args, **kwargs):
        return self._done(self.engine.network(*args, **kwargs))


def main() -> None:
    import dgps.run.runner
    import dgps.task.rollouts
    import dgps.train

    spec = os.environ.get(KILL_ENV)
    if spec:
        killer = KillCallback(spec)
        dgps.run.runner.run = functools.partial(dgps.run.runner.run, callbacks=[killer])
        engines = dgps.task.rollouts.ENGINES  # what dgps.run.accel.accel_for builds the run's engine from
        for name, cls in list(engines.items()):
            engines[name] = functools.partial(lambda cls: KillingRollouts(cls(), killer), cls)
    dgps.train.cli()


if __name__ == "__main__":
    main()
