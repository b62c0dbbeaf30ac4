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

__all__ = ["Overlap", "SerialExecution", "OverlappedExecution", "collected_ahead", "execution_for", "pipelined",
           "pipeline_thread", "supervised_worker"]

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
        cfg = comp.cfg
        if k + 1 >= cfg.iterations:  # the last iteration: nothing to do ahead
            yield Overlap()
            return
        model_state = comp.dynamics_model.state_dict()  # references: update() rebinds, never mutates
        bg_timer = PhaseTimer(iteration=k + 1, callbacks=timer.callbacks)
        pending = pipeline_thread().submit(collect, comp, new_local, k + 1, bg_timer)
        overlap = Overlap(worker=supervised_worker(cfg.threads) if cfg.supervised_worker and cfg.algo.train_policy
                          and comp.accel.supervised.uses_worker else None)
        try:
            yield overlap
        finally:
            with timer("background_wait"):
                concurrent.futures.wait([pending])  # never return while it still changes the model
        try:
            s1, ro1, dyn1, cost1 = pending.result()
            overlap.ahead = {"samples": s1, "rollouts": ro1, "dynamics": dyn1, "cost": cost1,
                             "seconds": dict(bg_timer.seconds), "model_state": model_state}
        except Exception as e:  # noqa: BLE001 - iteration k+1 redoes the work and raises it there
            comp.dynamics_model.load_state_dict(model_state)
            log.info("pipeline: iteration %d's sampling/dynamics fit failed ahead (%s); redone in its turn", k + 1, e)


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


def pipeline_thread() -> concurrent.futures.ThreadPoolExecutor:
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
