"""The run around Algorithm 1: `run(cfg, run_dir)` (the loop over `dgps.algo.mdgps.iteration`).

Everything that is not the algorithm: the run directory, atomic checkpoints and exact resume
(what a checkpoint holds: `dgps.run.checkpoint`), rolling back a non-finite supervised step, the
NaN guards of the metrics and the checkpoint, metrics.csv, the Rerun recording, SIGINT/SIGTERM
(`_StopFlag`), the progress bar, and the callbacks (`dgps.run.callbacks.RunCallback`) told of each
phase, metrics write and checkpoint (the crash tests' kill points: tests/crash_entry.py).
"""
from __future__ import annotations

import contextlib
import copy
import logging
import signal
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from dgps.algo import mdgps
from dgps.config import Config
from dgps.run.console import folded_warnings
from dgps.run.finite import NonFiniteError, clean_metrics, find_nonfinite
from dgps.algo.components import Components, build
from dgps.policy.network import make_optimizer
from dgps.run.callbacks import CallbackList, PhaseTimer, RunCallback
from dgps.run.recording import RolloutRecorder
from dgps.run.checkpoint import _check_resumable, checkpoint_state, load_for_resume, restore_state
from dgps.run.run_io import MetricsTable, remove_stale_temporaries, save_checkpoint

log = logging.getLogger(__name__)


def arm_points(comp: Components, q: torch.Tensor) -> np.ndarray:
    """q [..., n] -> polyline points [..., n + 2, 3] (base, joints, end effector)."""
    with torch.no_grad():
        return comp.robot.link_poses(q.to(torch.float64).cpu())[..., :3, 3].numpy()


def _recording_path(run_dir: Path, resumed: bool) -> Path:
    """rollouts.rrd for a fresh run; a resumed run continues in rollouts.resume<k>.rrd (k = 1, 2, ...)
    so the earlier recording is never overwritten (open them together in the viewer)."""
    if not resumed and not (run_dir / "rollouts.rrd").exists():
        return run_dir / "rollouts.rrd"
    k = 1
    while (run_dir / f"rollouts.resume{k}.rrd").exists():
        k += 1
    return run_dir / f"rollouts.resume{k}.rrd"


class RunRows(list):
    """The metrics rows of `run`; `stopped_by` is the signal number that stopped the run early (or None)."""

    stopped_by: int | None = None


def _report_exclusions(comp: Components, out: dict, m: dict) -> None:
    """Log why samples were excluded and why condition updates were kept; count policy-rollout failures."""
    k, N = m["iteration"], comp.cfg.samples
    ro, samples = out["rollouts"], out["samples"]
    usable = samples.usable().reshape(-1).cpu()
    steps = dict((b, t) for b, t, _ in ro.failures())
    for b in torch.nonzero(~usable).flatten().tolist():
        why = (f"simulation non-finite at step {steps[b]}" if b in steps else "non-finite cost")
        log.warning("iteration %d: condition %d sample %d excluded from every fit: %s", k, b // N, b % N, why)
    gro = out["global_rollouts"]
    if gro is None:  # no global policy (algo=trajopt)
        gro_failures = []
    else:
        m["n_failed_policy_rollouts"] = int((~gro.finite).sum())
        gro_failures = gro.failures()
    for b, t, _ in gro_failures:
        log.warning("iteration %d: global policy rollout from condition %d went non-finite at step %d", k, b, t)
    for i in range(comp.task.n_train):
        if not m.get(f"update_ok_c{i}", 1):
            log.warning("iteration %d: condition %d keeps its previous controller (update failed; fallback %s, "
                        "feasible %s)", k, i, m.get(f"fallback_c{i}"), m.get(f"feasible_c{i}"))


class RunSession:
    """One run's directory and learners around its iterations: `open` builds the components (or
    resumes from checkpoints/last.pt), `finish` writes an iteration's results (the NaN guards,
    metrics.csv, the recording, the checkpoint), `close` the recording and the figures. `run`
    drives one session; `dgps.run.batch.run_batch` drives S of them in lockstep."""

    def __init__(self, cfg: Config, run_dir: Path, callbacks: Sequence[RunCallback] = ()):
        self.cfg, self.run_dir = cfg, Path(run_dir)
        self.ck_dir = self.run_dir / "checkpoints"
        self.ck_dir.mkdir(parents=True, exist_ok=True)
        for p in remove_stale_temporaries(self.ck_dir) + remove_stale_temporaries(self.run_dir):
            log.info("removed %s left by an interrupted write", p)
        self.comp = comp = build(cfg)
        self.optimizer = make_optimizer(comp.policy, lr=cfg.task.policy.lr, weight_decay=cfg.task.policy.weight_decay)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.st = mdgps.initial_state(comp)
        rows: list[dict] = []
        last = self.ck_dir / "last.pt"
        self.resumed = last.exists()
        if self.resumed:
            ck = load_for_resume(last)
            _check_resumable(cfg, ck, last)
            self.st = restore_state(comp, ck, self.optimizer, self.generator)
            rows = list(ck["metrics"])
            log.info("resumed from %s at iteration %d", last, self.st.iteration)
            print(f"resumed from {last} at iteration {self.st.iteration}", flush=True)  # the console shows warnings only
        self.table = MetricsTable(self.run_dir / "metrics.csv", rows)
        if self.resumed and rows:
            self.table.write()  # drop rows of an iteration that finished after its checkpoint was taken
        self.rows = rows
        self.names = ([f"train_{i}" for i in range(comp.task.n_train)]
                      + [f"test_{i}" for i in range(len(comp.test_ids))])
        self.rec = RolloutRecorder(_recording_path(self.run_dir, self.resumed) if cfg.record else None,
                                   run_name=self.run_dir.name, spawn=cfg.spawn_viewer, time_stride=cfg.record_stride,
                                   robot=comp.robot)
        conds = comp.task.conditions
        self.rec.log_scene(torch.stack([c.target_position for c in conds]).numpy(),
                           torch.stack([c.obstacle_position for c in conds]).numpy(),
                           comp.task.obstacle_radius, comp.task.obstacle_height, self.names)
        self.callbacks = tuple(callbacks)
        self.tell = CallbackList(self.callbacks)

    @property
    def done(self) -> bool:
        return self.st.iteration >= self.cfg.iterations

    def timer(self) -> PhaseTimer:
        """The phase timer of the next iteration (each phase's start told to the callbacks)."""
        return PhaseTimer(iteration=self.st.iteration, callbacks=self.callbacks)

    def snapshot(self):
        """The network's and Adam's state before an iteration, for `finish`'s rollback."""
        return copy.deepcopy((self.comp.policy.state_dict(), self.optimizer.state_dict()))

    def finish(self, st, out: dict, timer: PhaseTimer, snapshot, stop_requested: bool = False) -> dict:
        """Iteration k's results written: a non-finite supervised step rolled back, exclusions
        logged, the recording, metrics.csv (non-finite cells emptied) and, every checkpoint_every,
        checkpoints/last.pt and policy_iter<k>.pt; `st` becomes the session's state. Returns the row."""
        cfg, comp, k = self.cfg, self.comp, self.st.iteration
        self.st = st
        m = out["metrics"]
        bad_net = find_nonfinite(comp.policy.state_dict())
        m["policy_update_ok"] = int(not bad_net)
        if bad_net:  # never let a NaN into the network: roll the supervised step back
            log.warning("iteration %d: the supervised step made %s non-finite; keeping the previous weights",
                        k, ", ".join(bad_net))
            comp.policy.load_state_dict(snapshot[0])
            self.optimizer.load_state_dict(snapshot[1])
        _report_exclusions(comp, out, m)
        with timer("logging"):
            M, N = comp.task.n_train, cfg.samples
            q = out["rollouts"].q.view(M, N, cfg.horizon + 1, -1)
            self.rec.log_rollouts(m["iteration"], self.names[:M], arm_points(comp, q), cfg.task.dt,
                                  good=None if out["good_idx"] is None else out["good_idx"].cpu().numpy(),
                                  bad=None if out["bad_idx"] is None else out["bad_idx"].cpu().numpy(), q=q)
            if out["global_rollouts"] is not None:
                gq = out["global_rollouts"].q
                self.rec.log_rollouts(m["iteration"], self.names, arm_points(comp, gq)[:, None], cfg.task.dt,
                                      label="policy", q=gq[:, None])
        for name, sec in timer.seconds.items():
            m[f"seconds_{name}"] = sec
        m["seconds_iteration"] = timer.total()
        m, nonfinite = clean_metrics(m)
        m["n_nonfinite_metrics"] = len(nonfinite)
        if nonfinite:
            log.warning("iteration %d: non-finite metrics written as empty cells: %s", k, ", ".join(nonfinite))
        self.rec.log_metrics(k, {n: v for n, v in m.items() if v is not None and not n.startswith("fallback")})
        self.table.append(m)
        self.rows = self.table.rows
        self.tell.metrics_written(k)
        if st.iteration % cfg.checkpoint_every == 0 or st.iteration == cfg.iterations or stop_requested:
            state = checkpoint_state(comp, st, self.optimizer, self.generator, self.rows)
            bad = find_nonfinite(state)
            if bad:
                raise NonFiniteError(f"iteration {k}: the new state holds non-finite values at {', '.join(bad)}; "
                                     f"refusing to checkpoint it (the last checkpoint is intact)")
            save_checkpoint(self.ck_dir / "last.pt", state, before_replace=lambda: self.tell.checkpoint_written(k))
            self.tell.checkpointed(k)
            # atomic like last.pt: `dgps.eval` may read the newest one while the run goes on
            save_checkpoint(self.ck_dir / f"policy_iter{k:03d}.pt", comp.policy.state_dict())
        return m

    def close(self) -> None:
        """The recording closed; figures/ drawn from metrics.csv (cfg.figures)."""
        self.rec.close()
        cfg = self.cfg
        if cfg.figures and self.rows:
            from dgps.run.run_figures import plot_run  # local: matplotlib only when figures=true

            plot_run(self.run_dir, title=f"{cfg.task.name} {cfg.algo.name} {cfg.dynamics.kind} seed {cfg.seed}")


def run(cfg: Config, run_dir: Path, callbacks: Sequence[RunCallback] = ()) -> RunRows:
    """Train for cfg.iterations, resuming from run_dir/checkpoints/last.pt if present; returns the metrics rows.

    After every iteration (every `checkpoint_every`) last.pt is replaced atomically, so a run killed
    at any point resumes from its last complete iteration; on the CPU the resumed run's metrics
    (except seconds_*) and weights are bitwise those of an uninterrupted run. SIGINT/SIGTERM stop
    after the current iteration's checkpoint (`RunRows.stopped_by`). NaN/Inf never reach the
    network (a non-finite supervised step is rolled back: policy_update_ok = 0), the checkpoint
    (refused) or metrics.csv (empty cell, counted in n_nonfinite_metrics). Every callback of
    `callbacks` (`dgps.run.callbacks.RunCallback`) is told of each phase, metrics write and
    checkpoint, in order.
    """
    session = RunSession(cfg, run_dir, callbacks)
    comp = session.comp
    stop = _StopFlag()
    bar = _progress(cfg, session.st.iteration)
    console = contextlib.ExitStack()  # with the bar, the loop's warnings become its warn= count
    warned = console.enter_context(folded_warnings(fold=cfg.progress))
    try:
        while not session.done and not stop.requested:
            timer = session.timer()
            snapshot = session.snapshot()
            st, out = mdgps.iteration(comp, session.st, session.optimizer, session.generator, timer)
            m = session.finish(st, out, timer, snapshot, stop.requested)
            bar.update(1)
            bar.set_postfix(**_postfix(m), **({"warn": warned.count} if warned.count else {}))
    finally:
        bar.close()
        console.close()
        session.rec.close()
        stop.restore()
    if warned.count:
        log.warning("%d warning(s) during the run, counted as warn= on the bar: see %s", warned.count,
                    session.run_dir / "train.log")
    session.close()
    result = RunRows(session.rows)
    if stop.requested:
        result.stopped_by = stop.signum
        log.warning("stopped by signal %s after iteration %d; resume by running again in %s", stop.signum,
                    session.st.iteration, session.run_dir)
    return result


def _postfix(m: dict) -> dict:
    """The progress bar's numbers of a metrics row."""
    return dict(safe=f"{m['safe_cost_total']:.3g}", dist=_fmt(m.get("final_dist_train")),
                samples=_fmt(m.get("sample_dist_train")), cost=f"{m['mean_sample_cost']:.3g}",
                s=f"{m['seconds_iteration']:.1f}")


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def _progress(cfg: Config, start: int):
    from tqdm.auto import tqdm

    return tqdm(total=cfg.iterations, initial=start, desc=f"{cfg.algo.name} s{cfg.seed}", disable=not cfg.progress,
                dynamic_ncols=True)


class _StopFlag:
    """SIGINT/SIGTERM ask the loop to stop after the current iteration's checkpoint; a second one stops now."""

    def __init__(self):
        self.requested = False
        self.signum: int | None = None
        self._old = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread
                pass

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self.signum = signum
        log.warning("signal %d: finishing this iteration and its checkpoint, then stopping", signum)

    def restore(self):
        for sig, h in self._old.items():
            signal.signal(sig, h)
