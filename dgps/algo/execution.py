"""How steps 9-10 of Algorithm 1 run: alone (`SerialExecution`), or beside the next iteration's
steps 3-4 in a pipeline thread (`OverlappedExecution`); `execution_for` picks one from the config.

Both are used the same way in `dgps.algo.mdgps.iteration`:

    with execution.next_collect_beside(collect, comp, new_local, k, timer) as overlap:
        ...steps 9-10 of iteration k, the supervised step in overlap.worker...
    overlap.ahead  # iteration k+1's steps 3-4 if they ran beside them (AlgoState.ahead), else None

and iteration k+1 takes them with `collected_ahead` (or runs `collect` itself).

The numbers are bitwise the same either way (tests/test_resume.py, test_pipeline_off_gives_the_same_run).
"""
from __future__ import annotations

import atexit
import concurrent.futures
import logging
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import torch

from dgps.config import Config
from dgps.policy.worker import SupervisedWorker
from dgps.run.callbacks import PhaseTimer

if TYPE_CHECKING:  # annotations only: dgps.algo.components imports this module
    from dgps.algo.components import Components
    from dgps.lqg import LinearGaussianPolicy

__all__ = ["Overlap", "SerialExecution", "OverlappedExecution", "collect_beside", "collected_ahead", "execution_for",
           "pipelined", "supervised_worker", "supervised_worker_for"]

log = logging.getLogger(__name__)


@dataclass
class Overlap:
    """What the block of `next_collect_beside` is given and leaves: worker, the supervised step's
    child process to use (`dgps.policy.worker.SupervisedWorker`, or None: in process); ahead, set
    on exit, iteration k+1's steps 3-4 done beside the block ({"samples", "rollouts", "dynamics",
    "cost", "seconds": their phases, "model_state": the dynamics model's state before they ran})
    or None."""

    worker: object | None = None
    ahead: dict | None = None


class SerialExecution:
    """Steps 9-10 alone (pipeline=false, CUDA, on-policy samples, the last iteration)."""

    @contextmanager
    def next_collect_beside(self, collect: Callable, comp: Components, new_local: LinearGaussianPolicy, k: int,
                            timer: PhaseTimer):
        """The block runs in process; nothing is done ahead (iteration k+1 runs `collect` in its turn)."""
        yield Overlap()


class OverlappedExecution(SerialExecution):
    """Steps 9-10 of iteration k beside iteration k+1's steps 3-4 (`collect`) in the pipeline thread.

    Those need only the new p_i (seeded noise, the dynamics model's own state), and torch and Warp
    release the GIL in their kernels; the supervised step's Adam loop runs in a child process
    (cfg.supervised_worker), whose small ops would otherwise share the GIL with the thread. CPU only:
    Warp's scoped CUDA stream is per device, not per thread. The numbers are bitwise those of
    `SerialExecution`."""

    @contextmanager
    def next_collect_beside(self, collect: Callable, comp: Components, new_local: LinearGaussianPolicy, k: int,
                            timer: PhaseTimer):
        """collect(comp, new_local, k + 1, its own timer) in the pipeline thread while the block runs
        (its phases go to a timer of iteration k + 1 with `timer`'s callbacks); on exit the block
        has waited for it (`background_wait`) and `Overlap.ahead` holds its result. If it failed,
        the dynamics model is put back as it was and ahead is None: iteration k+1 redoes the work
        in its turn and raises the error there, after this iteration's checkpoint, exactly as
        with pipeline=false."""
        if k + 1 >= comp.cfg.iterations:  # the last iteration: nothing to do ahead
            yield Overlap()
            return
        with collect_beside(lambda t: [collect(comp, new_local, k + 1, t)], [comp], k, timer) as overlap:
            yield overlap
        overlap.ahead = overlap.ahead[0] if overlap.ahead is not None else None


@contextmanager
def collect_beside(collect_next: Callable, comps: list, k: int, timer: PhaseTimer):
    """The pipeline shared by a run (`OverlappedExecution`) and a lockstep batch
    (`dgps.algo.lockstep`): collect_next(timer of iteration k + 1) -> one (samples, rollouts,
    dynamics, cost) per run of `comps`, in the pipeline thread while the block runs (with the
    supervised worker of `supervised_worker_for(comps[0])`); on exit the block has waited for it
    (`background_wait`) and `Overlap.ahead` holds one ahead dict per run, each with its dynamics
    model's state from before (for its checkpoint). If it failed, every model is put back and ahead
    is None: iteration k+1 redoes the work in its turn and raises the error there, after this
    iteration's checkpoint, exactly as with pipeline=false."""
    # references: update() rebinds, never mutates
    model_states = [c.dynamics_model.state_dict() for c in comps]
    bg_timer = PhaseTimer(iteration=k + 1, callbacks=timer.callbacks)
    pending = _pipeline_thread().submit(collect_next, bg_timer)
    overlap = Overlap(worker=supervised_worker_for(comps[0]))
    try:
        yield overlap
    finally:
        with timer("background_wait"):
            concurrent.futures.wait([pending])  # never return while it still changes a model
    try:
        overlap.ahead = [{"samples": s1, "rollouts": ro1, "dynamics": d1, "cost": c1,
                          "seconds": dict(bg_timer.seconds), "model_state": ms}
                         for (s1, ro1, d1, c1), ms in zip(pending.result(), model_states)]
    except Exception as e:  # noqa: BLE001 - iteration k+1 redoes the work and raises it there
        for c, ms in zip(comps, model_states):
            c.dynamics_model.load_state_dict(ms)
        log.info("pipeline: iteration %d's sampling/dynamics fit failed ahead (%s); redone in its turn", k + 1, e)


def supervised_worker_for(comp: Components):
    """The supervised step's child process where the run's Adam loop goes there (the pipeline
    with cfg.supervised_worker, a policy to train, a trainer that uses it), else None."""
    cfg = comp.cfg
    use = cfg.supervised_worker and cfg.algo.train_policy and comp.accel.supervised.uses_worker
    return supervised_worker(cfg.threads) if use else None


def collected_ahead(ahead: dict | None, timer: PhaseTimer):
    """(samples, rollouts, dynamics, cost) of an iteration's steps 3-4 if the pipeline ran them
    beside the previous iteration's steps 9-10 (`AlgoState.ahead`; their phases join `timer` as
    background phases), else None."""
    if ahead is None:
        return None
    timer.seconds.update(ahead["seconds"])
    timer.background.update(ahead["seconds"])
    return tuple(ahead[n] for n in ("samples", "rollouts", "dynamics", "cost"))


def execution_for(cfg: Config, device: torch.device) -> SerialExecution:
    """`OverlappedExecution` where the loop may overlap iterations (`pipelined`), else `SerialExecution`."""
    return OverlappedExecution() if pipelined(cfg, device) else SerialExecution()


def pipelined(cfg: Config, device: torch.device) -> bool:
    """Whether the loop overlaps iterations (`pipeline`; CPU only, see `OverlappedExecution`)."""
    # on-policy samples need the network of step 9, so nothing can run beside it
    return cfg.pipeline and device.type == "cpu" and cfg.algo.sample_from == "local"


_PIPELINE: concurrent.futures.ThreadPoolExecutor | None = None


def _pipeline_thread() -> concurrent.futures.ThreadPoolExecutor:
    global _PIPELINE
    if _PIPELINE is None:
        _PIPELINE = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="dgps-pipeline")
    return _PIPELINE


_WORKER = None


def supervised_worker(threads: int):
    """The process-wide `SupervisedWorker` (started on first use, or early by
    `dgps.algo.components.build`; replaced if the thread count changes; closed when this process
    exits)."""
    global _WORKER
    if _WORKER is None or _WORKER.threads != threads:
        if _WORKER is not None:
            _WORKER.close()
        _WORKER = SupervisedWorker(threads)
        atexit.register(_WORKER.close)
    return _WORKER
