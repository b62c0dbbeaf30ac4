"""S runs of one task trained in one process: `run_batch(cfgs, run_dirs)`, the loop over
`dgps.algo.lockstep.lockstep_iteration`.

Each run keeps its own `dgps.run.runner.RunSession`: its run directory holds what a run alone
writes (resolved config, metrics.csv, checkpoints/last.pt and policy_iter<k>.pt, rollouts.rrd,
figures/), in the same checkpoint format, so a run of a batch resumes in the batch or alone
(`python -m dgps.train resume=<run dir>`) and `dgps.eval` reads it. Runs resumed at different
iterations catch up in lockstep: an iteration batches the runs at the smallest iteration not yet
done. SIGINT/SIGTERM stop after the current iteration's checkpoints.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

from dgps.algo.lockstep import check_batchable, lockstep_iteration
from dgps.config import Config
from dgps.run.runner import RunRows, RunSession, _StopFlag, _postfix
from dgps.run.run_io import write_resolved_config

log = logging.getLogger(__name__)

__all__ = ["run_batch"]


def run_batch(cfgs: Sequence[Config], run_dirs: Sequence[Path], supervised=None, progress: bool = True
              ) -> list[RunRows]:
    """Train every run to its cfg.iterations, S at a time; returns each run's metrics rows.
    `supervised` is lockstep_iteration's step 9 (None: each run's in turn)."""
    from tqdm.auto import tqdm

    cfgs, run_dirs = list(cfgs), [Path(d) for d in run_dirs]
    if len(cfgs) != len(run_dirs) or not cfgs:
        raise ValueError(f"run_batch: {len(cfgs)} configs for {len(run_dirs)} run directories")
    if len(set(d.resolve() for d in run_dirs)) != len(run_dirs):
        raise ValueError("run_batch: two runs share a run directory")
    check_batchable(cfgs)
    sessions = []
    for cfg, d in zip(cfgs, run_dirs):
        d.mkdir(parents=True, exist_ok=True)
        write_resolved_config(d, cfg)  # as `python -m dgps.train` does on every start
        sessions.append(RunSession(cfg, d))
    stop = _StopFlag()
    total = sum(c.iterations for c in cfgs)
    bar = tqdm(total=total, initial=sum(s.st.iteration for s in sessions), disable=not progress,
               desc=f"batch of {len(sessions)}", dynamic_ncols=True)
    try:
        while not stop.requested:
            todo = [s for s in sessions if not s.done]
            if not todo:
                break
            k = min(s.st.iteration for s in todo)
            group = [s for s in todo if s.st.iteration == k]
            timer = group[0].timer()
            snapshots = [s.snapshot() for s in group]
            results = lockstep_iteration([s.comp for s in group], [s.st for s in group],
                                         [s.optimizer for s in group], [s.generator for s in group], timer,
                                         supervised=supervised)
            for s, (st, out), snap in zip(group, results, snapshots):
                m = s.finish(st, out, timer, snap, stop.requested)
            bar.update(len(group))
            bar.set_postfix(iteration=k, runs=len(group), **_postfix(m))
    finally:
        bar.close()
        for s in sessions:
            s.rec.close()
        stop.restore()
    out = []
    for s in sessions:
        s.close()
        rows = RunRows(s.rows)
        if stop.requested:
            rows.stopped_by = stop.signum
        out.append(rows)
    if stop.requested:
        log.warning("stopped by signal %s; run the batch again to resume every run", stop.signum)
    return out
