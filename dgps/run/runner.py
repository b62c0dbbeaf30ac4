"""The run around Algorithm 1: `run(cfg, run_dir)` (the loop over `dgps.algo.mdgps.iteration`).

Everything that is not the algorithm: the run directory, atomic checkpoints and exact resume
(`checkpoint_state` / `restore_state`, `_check_resumable`, `load_for_resume`), rolling back a
non-finite supervised step, the NaN guards of the metrics and the checkpoint, metrics.csv, the
Rerun recording, SIGINT/SIGTERM (`_StopFlag`), the progress bar, and an optional `RunObserver`
told of each phase, rollout step, metrics write and checkpoint (the crash tests' kill points:
tests/crash_entry.py). `dgps.algo.mdgps` re-exports these names (`from dgps.algo.mdgps import run` works).
"""
from __future__ import annotations

import contextlib
import copy
import logging
import random
import signal
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

import dgps.lqg as lqg
from dgps.algo import mdgps
from dgps.config import INERT_WHEN_ABSENT, RUN_CONTROL_FIELDS, Config, ConfigError, flatten
from dgps.run.console import folded_warnings
from dgps.algo.dualist_bounds import BoundState
from dgps.run.finite import NonFiniteError, clean_metrics, find_nonfinite
from dgps.algo.mdgps import AlgoState, Components, PhaseTimer
from dgps.policy.network import make_optimizer
from dgps.run.recording import RolloutRecorder
from dgps.run.run_io import MetricsTable, load_checkpoint, remove_stale_temporaries, save_checkpoint
from dgps.task.sampling import observe_steps

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------
# checkpoints
# ----------------------------------------------------------------------------------------------
def _lg_dict(obj) -> dict | None:
    """LinearGaussianPolicy/-Dynamics/QuadraticCost -> {'type', every field incl. cached factors} (CPU).

    The cached factors (chol, inv_cov, ...) are saved as they are, not recomputed on load: the solver
    may have built them another way, and recomputing would break the bitwise resume."""
    if obj is None:
        return None
    return {"type": type(obj).__name__, **{n: t.detach().cpu() for n, t in obj._all_tensors().items()}}


def _lg_obj(d: dict | None, device):
    """Inverse of `_lg_dict`, on `device`."""
    if d is None:
        return None

    cls = getattr(lqg, d["type"])
    obj = object.__new__(cls)
    for n in cls._tensor_fields + cls._cached_fields:
        object.__setattr__(obj, n, d[n].to(device))
    return obj


def arm_points(comp: Components, q: torch.Tensor) -> np.ndarray:
    """q [..., n] -> polyline points [..., n + 2, 3] (base, joints, end effector)."""
    with torch.no_grad():
        return comp.robot.link_poses(q.to(torch.float64).cpu())[..., :3, 3].numpy()


CHECKPOINT_FORMAT = 2


def _config_dict(cfg: Config) -> dict:
    return asdict(cfg)


def checkpoint_state(comp: Components, st: AlgoState, optimizer, generator, rows: list) -> dict:
    """Everything the next iteration needs (CPU tensors), plus the config and the metrics so far.

    Network weights and buffers (input standardization, Sigma_theta), Adam state, the supervised
    step's minibatch generator, torch/NumPy/Python (and CUDA) global RNGs, p_i, step multipliers,
    the eta, omega and nu warm starts, last iteration's pbar/p_i/dynamics/cost for the step rule, the dynamics
    model's state (sample buffer and GMM warm start).
    """
    prev = None if st.prev is None else {k: _lg_dict(v) for k, v in st.prev.items()}
    ck = {
        "format": CHECKPOINT_FORMAT, "config": _config_dict(comp.cfg),
        "iteration": st.iteration, "local": _lg_dict(st.local), "step_mult": st.step_mult.cpu(),
        "eta": st.eta.cpu(), "omega": st.omega, "nu": st.nu, "prev": prev,
        "bounds": None if st.bounds is None else st.bounds.as_dict(),
        "policy": _to(comp.policy.state_dict(), "cpu"),
        "optimizer": _to(optimizer.state_dict(), "cpu"),
        "generator": generator.get_state(), "torch_rng": torch.get_rng_state(),
        "numpy_rng": np.random.get_state(), "python_rng": random.getstate(),
        "dynamics_model": _to(st.ahead["model_state"] if st.ahead is not None
                              else comp.dynamics_model.state_dict(), "cpu"), "metrics": rows,
    }
    if comp.device.type == "cuda":
        ck["cuda_rng"] = torch.cuda.get_rng_state_all()
    return ck


def restore_state(comp: Components, ck: dict, optimizer, generator) -> AlgoState:
    """Inverse of `checkpoint_state`: loads learners and RNGs in place, returns the AlgoState."""
    comp.policy.load_state_dict(ck["policy"])
    optimizer.load_state_dict(ck["optimizer"])  # moves the state to the parameters' device
    generator.set_state(ck["generator"])
    torch.set_rng_state(ck["torch_rng"])
    if "numpy_rng" in ck:
        np.random.set_state(ck["numpy_rng"])
        random.setstate(ck["python_rng"])
    if "cuda_rng" in ck and comp.device.type == "cuda":
        torch.cuda.set_rng_state_all(ck["cuda_rng"])
    comp.dynamics_model.load_state_dict(_to(ck["dynamics_model"], comp.device))
    prev = None if ck["prev"] is None else {k: _lg_obj(v, comp.device) for k, v in ck["prev"].items()}
    return AlgoState(ck["iteration"], _lg_obj(ck["local"], comp.device), ck["step_mult"].cpu(),
                     ck["eta"].cpu(), prev, omega=ck.get("omega"), nu=ck.get("nu"),
                     bounds=None if ck.get("bounds") is None else BoundState.from_dict(ck["bounds"]))


def _to(obj, device):
    """Nested dicts/lists/tuples of tensors moved to `device` (other leaves unchanged)."""
    if torch.is_tensor(obj):
        return obj.to(device)
    if isinstance(obj, dict):
        return {k: _to(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to(v, device) for v in obj)
    return obj


def _check_resumable(cfg: Config, ck: dict, path: Path) -> None:
    """A checkpoint continues only the run it came from: every field outside RUN_CONTROL_FIELDS must match."""
    if "config" not in ck:
        return
    old, new = flatten(ck["config"]), flatten(_config_dict(cfg))
    diff = [k for k in sorted(set(old) | set(new))
            if k.split(".")[0] not in RUN_CONTROL_FIELDS and old.get(k) != new.get(k)
            and not (k in INERT_WHEN_ABSENT and k not in old)]
    if diff:
        k = diff[0]
        raise ConfigError(f"config error: {k} = {new.get(k)!r}: the checkpoint {path} was written with "
                          f"{k} = {old.get(k)!r}; resume with the run's own config ({len(diff)} field(s) differ)")


def load_for_resume(path: Path) -> dict:
    try:
        ck = load_checkpoint(path)
    except Exception as e:  # noqa: BLE001 - any unpickling problem is a bad file
        raise ConfigError(f"config error: resume: {str(path)!r} is not a readable checkpoint "
                          f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(ck, dict) or "iteration" not in ck or "policy" not in ck:
        raise ConfigError(f"config error: resume: {str(path)!r} is not a dgps checkpoint")
    return ck


def _recording_path(run_dir: Path, resumed: bool) -> Path:
    """rollouts.rrd for a fresh run; a resumed run continues in rollouts.resume<k>.rrd (k = 1, 2, ...)
    so the earlier recording is never overwritten (open them together in the viewer)."""
    if not resumed and not (run_dir / "rollouts.rrd").exists():
        return run_dir / "rollouts.rrd"
    k = 1
    while (run_dir / f"rollouts.resume{k}.rrd").exists():
        k += 1
    return run_dir / f"rollouts.resume{k}.rrd"


class RunObserver:
    """What `run` tells an observer: every method is a no-op here; override the ones you need
    (the crash tests' `tests.crash_entry.KillObserver` stops the process at one of these points)."""

    def phase_started(self, name: str, k: int) -> None:
        """A timer phase of iteration k starts (the `seconds_*` names; "sampling", "dynamics_fit" and
        "cost_expansion" of iteration k may start in the pipeline thread during iteration k-1)."""

    def step(self, t: int) -> None:
        """Control step t of a rollout, called in the thread that runs it (the pipeline thread's too)."""

    def metrics_written(self, k: int) -> None:
        """metrics.csv got iteration k's row."""

    def checkpoint_written(self, k: int) -> None:
        """The checkpoint's temporary file is written and synced; the rename to last.pt is not done."""

    def checkpointed(self, k: int) -> None:
        """last.pt holds iteration k."""


@dataclass
class _ObservedTimer(PhaseTimer):
    """PhaseTimer that also tells the observer of each phase start."""

    observer: RunObserver = field(default_factory=RunObserver)
    iteration: int = 0

    def for_iteration(self, k: int) -> "PhaseTimer":
        return _ObservedTimer(observer=self.observer, iteration=k)

    @contextmanager
    def __call__(self, name: str):
        self.observer.phase_started(name, self.iteration)
        with PhaseTimer.__call__(self, name):
            yield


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


def run(cfg: Config, run_dir: Path, observer: RunObserver | None = None) -> RunRows:
    """Train for cfg.iterations, resuming from run_dir/checkpoints/last.pt if present; returns the metrics rows.

    After every iteration (every `checkpoint_every`) last.pt is replaced atomically, so a run killed
    at any point resumes from its last complete iteration; on the CPU the resumed run's metrics
    (except seconds_*) and weights are bitwise those of an uninterrupted run. SIGINT/SIGTERM stop
    after the current iteration's checkpoint (`RunRows.stopped_by`). NaN/Inf never reach the
    network (a non-finite supervised step is rolled back: policy_update_ok = 0), the checkpoint
    (refused) or metrics.csv (empty cell, counted in n_nonfinite_metrics). `observer` (a
    `RunObserver`) is told of each phase, rollout step, metrics write and checkpoint.
    """
    run_dir = Path(run_dir)
    ck_dir = run_dir / "checkpoints"
    ck_dir.mkdir(parents=True, exist_ok=True)
    for p in remove_stale_temporaries(ck_dir) + remove_stale_temporaries(run_dir):
        log.info("removed %s left by an interrupted write", p)
    comp = mdgps.build(cfg)
    optimizer = make_optimizer(comp.policy, lr=cfg.task.policy.lr)
    generator = torch.Generator().manual_seed(cfg.seed)
    st = mdgps.initial_state(comp)
    rows: list[dict] = []
    last = ck_dir / "last.pt"
    resumed = last.exists()
    if resumed:
        ck = load_for_resume(last)
        _check_resumable(cfg, ck, last)
        st = restore_state(comp, ck, optimizer, generator)
        rows = list(ck["metrics"])
        log.info("resumed from %s at iteration %d", last, st.iteration)
        print(f"resumed from {last} at iteration {st.iteration}", flush=True)  # the console shows warnings only
    table = MetricsTable(run_dir / "metrics.csv", rows)
    if resumed and rows:
        table.write()  # drop rows of an iteration that finished after its checkpoint was taken
    names = [f"train_{i}" for i in range(comp.task.n_train)] + [f"test_{i}" for i in range(len(comp.test_ids))]
    rec = RolloutRecorder(_recording_path(run_dir, resumed) if cfg.record else None, run_name=run_dir.name,
                          spawn=cfg.spawn_viewer, time_stride=cfg.record_stride, robot=comp.robot)
    conds = comp.task.conditions
    rec.log_scene(torch.stack([c.target_position for c in conds]).numpy(),
                  torch.stack([c.obstacle_position for c in conds]).numpy(),
                  comp.task.obstacle_radius, comp.task.obstacle_height, names)
    stop = _StopFlag()
    bar = _progress(cfg, st.iteration)
    console = contextlib.ExitStack()  # with the bar, the loop's warnings become its warn= count
    warned = console.enter_context(folded_warnings(fold=cfg.progress))
    observed = observer is not None
    observer = observer if observed else RunObserver()
    if observed:  # every rollout's control steps too (dgps.task.sampling calls it)
        console.enter_context(observe_steps(observer.step))
    try:
        while st.iteration < cfg.iterations and not stop.requested:
            k = st.iteration
            timer = _ObservedTimer(observer=observer, iteration=k) if observed else PhaseTimer()
            snapshot = copy.deepcopy((comp.policy.state_dict(), optimizer.state_dict()))
            st, out = mdgps.iteration(comp, st, optimizer, generator, timer)
            m = out["metrics"]
            bad_net = find_nonfinite(comp.policy.state_dict())
            m["policy_update_ok"] = int(not bad_net)
            if bad_net:  # never let a NaN into the network: roll the supervised step back
                log.warning("iteration %d: the supervised step made %s non-finite; keeping the previous weights",
                            k, ", ".join(bad_net))
                comp.policy.load_state_dict(snapshot[0])
                optimizer.load_state_dict(snapshot[1])
            _report_exclusions(comp, out, m)
            with timer("logging"):
                M, N = comp.task.n_train, cfg.samples
                q = out["rollouts"].q.view(M, N, cfg.horizon + 1, -1)
                rec.log_rollouts(m["iteration"], names[:M], arm_points(comp, q), cfg.task.dt,
                                 good=None if out["good_idx"] is None else out["good_idx"].cpu().numpy(),
                                 bad=None if out["bad_idx"] is None else out["bad_idx"].cpu().numpy(), q=q)
                if out["global_rollouts"] is not None:
                    gq = out["global_rollouts"].q
                    rec.log_rollouts(m["iteration"], names, arm_points(comp, gq)[:, None], cfg.task.dt,
                                     label="policy", q=gq[:, None])
            for name, sec in timer.seconds.items():
                m[f"seconds_{name}"] = sec
            m["seconds_iteration"] = timer.total()
            m, nonfinite = clean_metrics(m)
            m["n_nonfinite_metrics"] = len(nonfinite)
            if nonfinite:
                log.warning("iteration %d: non-finite metrics written as empty cells: %s", k, ", ".join(nonfinite))
            rec.log_metrics(k, {n: v for n, v in m.items() if v is not None and not n.startswith("fallback")})
            table.append(m)
            rows = table.rows
            observer.metrics_written(k)
            if st.iteration % cfg.checkpoint_every == 0 or st.iteration == cfg.iterations or stop.requested:
                state = checkpoint_state(comp, st, optimizer, generator, rows)
                bad = find_nonfinite(state)
                if bad:
                    raise NonFiniteError(f"iteration {k}: the new state holds non-finite values at {', '.join(bad)}; "
                                         f"refusing to checkpoint it (the last checkpoint is intact)")
                save_checkpoint(last, state, before_replace=lambda: observer.checkpoint_written(k))
                observer.checkpointed(k)
                # atomic like last.pt: `dgps.eval` may read the newest one while the run goes on
                save_checkpoint(ck_dir / f"policy_iter{k:03d}.pt", comp.policy.state_dict())
            bar.update(1)
            bar.set_postfix(safe=f"{m['safe_cost_total']:.3g}", dist=_fmt(m.get("final_dist_train")),
                            samples=_fmt(m.get("sample_dist_train")),
                            cost=f"{m['mean_sample_cost']:.3g}", s=f"{m['seconds_iteration']:.1f}",
                            **({"warn": warned.count} if warned.count else {}))
    finally:
        bar.close()
        console.close()
        rec.close()
        stop.restore()
    if warned.count:
        log.warning("%d warning(s) during the run, counted as warn= on the bar: see %s", warned.count,
                    run_dir / "train.log")
    if cfg.figures and rows:
        from dgps.run.run_figures import plot_run  # local: matplotlib only when figures=true

        plot_run(run_dir, title=f"{cfg.task.name} {cfg.algo.name} {cfg.dynamics.kind} seed {cfg.seed}")
    result = RunRows(rows)
    if stop.requested:
        result.stopped_by = stop.signum
        log.warning("stopped by signal %s after iteration %d; resume by running again in %s", stop.signum,
                    st.iteration, run_dir)
    return result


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
