"""Evaluate a trained run's global policy:

    python -m dgps.eval <run dir> [iteration=N] [conditions=train,test] [samples=K] [seed=S] [out=<dir>]

Loads the run's config (<run dir>/config_resolved.yaml, through `dgps.config.to_typed`) and the
network saved after iteration N (<run dir>/checkpoints/policy_iterNNN.pt; default the latest),
builds the components with `dgps.algo.components.build` and rolls the policy out from each condition of the
chosen splits (default train and test):

- always one noise-free rollout per condition, exactly `dgps.algo.mdgps.sample_global`'s;
- with samples=K > 0 also K noisy rollouts per condition, u_t = mu_theta(x_t) + chol(Sigma_theta)
  n_t with Sigma_theta the network's `action_cov` and n_t the loop's smoothed exploration noise
  (`dgps.task.noise.exploration_noise`) drawn from `seed` (default the run's seed) and a stream of its
  own (`EVAL_NOISE_STREAM`): reproducible, the same for every checkpoint of a run, and never the
  noise of a training sample.

Per rollout: the end effector's final distance to the target (m), the safe-distance cost
(`task.cost.safe_distance_cost`: sum over the T steps of max(d_safe - d_t, 0), in m), the
smallest signed distance to the obstacle (m) and whether it touched the obstacle (d_t < 0 at any
of the T steps, as the loop's `n_touch`). Prints a table (one line per condition) and writes
eval.json (rows, per-condition and per-split summaries) and eval.csv (rows) into `out` (default
<run dir>/eval_iterNNN/); when the run records (`record`), also eval.rrd, a Rerun recording of
the rollouts (the policy blue, noisy rollouts grey, as `dgps.run.recording` draws them).

Exit status: 0 done (and for -h / --help, which prints this text); 2 a user error (one line on
stderr naming the argument and what is allowed).
"""
from __future__ import annotations

import csv
import io
import json
import math
import re
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from omegaconf import OmegaConf

from dgps.config import Config, ConfigError, compose_dict, to_typed
from dgps.run.console import quiet_warp
from dgps.algo.components import build
from dgps.algo.mdgps import sample_global
from dgps.run.runner import arm_points
from dgps.run.recording import RolloutRecorder
from dgps.run.run_io import RESOLVED_CONFIG_NAME, atomic_write_bytes
from dgps.task.rollout_result import Rollouts
from dgps.task.sampling import final_distance, noisy_policy_rollouts

SPLITS = ("train", "test")
# the `iteration` index of the evaluation's noise in `noise_seed(seed, iteration, condition,
# sample)`: far beyond any training iteration, so an evaluation never replays a training sample's
# noise, and one index for every checkpoint, so iterations are compared on the same noise
EVAL_NOISE_STREAM = 2**31 - 1
ARGUMENTS = ("iteration", "conditions", "samples", "seed", "out")
USAGE = ("usage: python -m dgps.eval <run dir> [iteration=N] [conditions=train,test] [samples=K] "
         "[seed=S] [out=<dir>]")
_POLICY_FILE = re.compile(r"policy_iter(\d+)\.pt")


class EvalError(ConfigError):
    """A user error on the command line of `dgps.eval`: one line, exit status 2."""


def _fail(name: str, value, allowed: str) -> None:
    raise EvalError(f"eval error: {name} = {value!r}: {allowed}")


# ----------------------------------------------------------------------------------------------
# arguments
# ----------------------------------------------------------------------------------------------
@dataclass
class EvalArgs:
    """The command line: the run directory and its key=value options (None: the default)."""

    run_dir: Path
    iteration: int | None = None  # None: the latest saved
    conditions: tuple[str, ...] = SPLITS
    samples: int = 0  # noisy rollouts per condition besides the noise-free one
    seed: int | None = None  # None: the run's seed
    out: Path | None = None  # None: <run dir>/eval_iterNNN


def _int(name: str, text: str, lo: int) -> int:
    try:
        v = int(text)
    except ValueError:
        _fail(name, text, "must be an integer")
    if v < lo:
        _fail(name, v, f"must be >= {lo}")
    return v


def parse_conditions(text: str) -> tuple[str, ...]:
    """'train', 'test', 'train,test' (any order, no repeats) -> the splits in SPLITS order."""
    parts = [p.strip() for p in text.split(",")]
    if not parts or any(p not in SPLITS for p in parts) or len(set(parts)) != len(parts):
        _fail("conditions", text, "allowed: train, test or train,test")
    return tuple(s for s in SPLITS if s in parts)


def help_text() -> str:
    """What -h / --help prints: the usage line, then this module's docstring (the options' meaning).
    Not argparse: the key=value options keep their one-line errors (`EvalError`)."""
    return f"{USAGE}\n\n{__doc__.strip()}"


def wants_help(argv: list[str]) -> bool:
    return any(a in ("-h", "--help") for a in argv)


def parse_args(argv: list[str]) -> EvalArgs:
    """`<run dir> [key=value ...]` -> EvalArgs; EvalError for anything else."""
    if not argv or ("=" in argv[0] and argv[0].split("=", 1)[0] in ARGUMENTS):
        raise EvalError(f"eval error: run dir: missing; {USAGE}")
    args = EvalArgs(Path(argv[0]).expanduser())
    for a in argv[1:]:
        key, sep, value = a.partition("=")
        if not sep or key not in ARGUMENTS:
            raise EvalError(f"eval error: {a!r}: unknown argument; allowed: {', '.join(k + '=' for k in ARGUMENTS)}")
        if key == "iteration":
            args.iteration = _int(key, value, 0)
        elif key == "samples":
            args.samples = _int(key, value, 0)
        elif key == "seed":
            args.seed = _int(key, value, 0)
        elif key == "conditions":
            args.conditions = parse_conditions(value)
        else:
            args.out = Path(value).expanduser()
    return args


# ----------------------------------------------------------------------------------------------
# the run: config, saved policies, components
# ----------------------------------------------------------------------------------------------
def saved_iterations(run_dir: Path) -> dict[int, Path]:
    """Iteration -> its saved network, from <run dir>/checkpoints/policy_iterNNN.pt (sorted)."""
    ck_dir = Path(run_dir) / "checkpoints"
    found = {}
    if ck_dir.is_dir():
        for p in ck_dir.iterdir():
            m = _POLICY_FILE.fullmatch(p.name)
            if m and p.is_file():
                found[int(m.group(1))] = p
    return dict(sorted(found.items()))


def check_run_dir(run_dir: Path) -> None:
    """A directory written by dgps.train: config_resolved.yaml present (EvalError otherwise)."""
    if not run_dir.is_dir():
        _fail("run dir", str(run_dir), "not a directory (give a run directory written by dgps.train)")
    if not (run_dir / RESOLVED_CONFIG_NAME).is_file():
        _fail("run dir", str(run_dir), f"no {RESOLVED_CONFIG_NAME} (not a run directory written by dgps.train)")


def policy_file(run_dir: Path, iteration: int | None) -> tuple[int, Path]:
    """(iteration, path) of the network to evaluate: `iteration`'s, or the latest when None."""
    saved = saved_iterations(run_dir)
    if not saved:
        _fail("run dir", str(run_dir), "no saved policy (checkpoints/policy_iterNNN.pt): the run has not "
              "finished an iteration")
    if iteration is None:
        iteration = max(saved)
    if iteration not in saved:
        _fail("iteration", iteration, f"not saved in {run_dir / 'checkpoints'}; saved: "
              f"{', '.join(map(str, saved))}")
    return iteration, saved[iteration]


def load_run_config(run_dir: Path) -> Config:
    """The run's typed config from config_resolved.yaml (validated as at start-up: ConfigError).
    A field the run predates takes conf/'s value."""
    return to_typed(OmegaConf.merge(compose_dict(), OmegaConf.load(run_dir / RESOLVED_CONFIG_NAME)))


def load_policy_state(path: Path) -> dict:
    """The state_dict `dgps.run.runner.run` saved (weights, x_mean, x_std, standardized, action_cov)."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - a truncated or foreign file is a user error
        _fail("iteration", path.name, f"{path} is not a readable policy file ({type(e).__name__})")
    if not isinstance(state, dict) or "action_cov" not in state:
        _fail("iteration", path.name, f"{path} is not a saved global policy")
    return state


def build_for_eval(cfg: Config, policy_state: dict):
    """`dgps.algo.components.build` of the run's config with the saved network loaded (in eval mode).

    Built without the loop's pipeline and supervised worker (run-control fields: they change no
    number), so no child process starts for an evaluation."""
    comp = build(replace(cfg, pipeline=False, supervised_worker=False))
    comp.policy.load_state_dict(policy_state)
    comp.policy.eval()
    return comp


# ----------------------------------------------------------------------------------------------
# rollouts and their measures
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Condition:
    """One evaluated condition: its split, its index in the split, its index in task.conditions."""

    split: str
    index: int
    cid: int

    @property
    def name(self) -> str:
        return f"{self.split}_{self.index}"  # the names of the training run's recording


def select_conditions(comp, splits: tuple[str, ...]) -> list[Condition]:
    """The conditions of `splits`, train before test; EvalError for an explicitly chosen empty split."""
    ids = {"train": comp.train_ids.tolist(), "test": comp.test_ids.tolist()}
    if len(splits) == 1 and not ids[splits[0]]:
        _fail("conditions", splits[0], f"this run has no {splits[0]} conditions")
    return [Condition(s, j, c) for s in splits for j, c in enumerate(ids[s])]


def _select_rollouts(ro, idx: torch.Tensor):
    """Rollouts restricted to batch rows idx [B']."""
    idx = idx.to(ro.x.device)
    return Rollouts(ro.x[idx], ro.u[idx], ro.q[idx], ro.qd[idx], ro.finite[idx],
                    None if ro.fail_step is None else ro.fail_step[idx])


def noise_free_rollouts(comp, ids: torch.Tensor):
    """`sample_global`'s rollouts and final distances [B] of conditions ids [B]: sample_global
    itself (every condition) restricted to ids, so the numbers are exactly the loop's."""
    ro, dist = sample_global(comp)
    return _select_rollouts(ro, ids), dist[ids.to(dist.device)]


@torch.no_grad()
def noisy_rollouts(comp, ids: torch.Tensor, n: int, seed: int):
    """n noisy rollouts of the global policy per condition ids [C]: u_t = mu_theta(x_t) +
    chol(Sigma_theta) n_t, rows ordered condition-major [C * n]. The noise of (condition, sample)
    depends only on seed, the condition's index in task.conditions and the sample index (the same
    whatever other conditions are evaluated). Returns the rollouts and their final distances [C * n]."""
    ro = noisy_policy_rollouts(comp, ids, n, seed, EVAL_NOISE_STREAM)
    return ro, final_distance(comp, ro, ids.repeat_interleave(n))


def rollout_measures(comp, ro, final_dist: torch.Tensor) -> dict[str, list]:
    """Per rollout [B]: final_distance_m, safe_distance_cost (m, summed over the T steps),
    min_obstacle_distance_m, touched_obstacle (d_t < 0 at some step), finite; a rollout whose
    simulation went non-finite has NaN measures and touched None."""
    d = comp.task.cost.distance(ro.x)  # [B, T] signed distance to the obstacle surface, m
    safe = comp.task.cost.safe_distance_cost(ro.x)  # [B]
    ok = ro.finite.cpu().tolist()
    nan = float("nan")
    return {
        "final_distance_m": [float(v) if f else nan for v, f in zip(final_dist.cpu().tolist(), ok)],
        "safe_distance_cost": [float(v) if f else nan for v, f in zip(safe.cpu().tolist(), ok)],
        "min_obstacle_distance_m": [float(v) if f else nan for v, f in zip(d.min(-1).values.cpu().tolist(), ok)],
        "touched_obstacle": [bool(v) if f else None for v, f in zip((d < 0).any(-1).cpu().tolist(), ok)],
        "finite": [bool(f) for f in ok],
    }


@dataclass
class Evaluation:
    """What one evaluation measured: `rows` (one per rollout, see ROW_FIELDS) and the settings."""

    run_dir: Path
    iteration: int
    policy_path: Path
    seed: int
    samples: int
    conditions: list[Condition]
    rows: list[dict] = field(default_factory=list)
    # for the recording: the joint paths q [C, 1, T+1, n] and [C, K, T+1, n]
    policy_q: torch.Tensor | None = None
    noisy_q: torch.Tensor | None = None
    comp: object | None = None  # the built components (dgps.algo.components.Components), for the recording


ROW_FIELDS = ("condition", "split", "index", "rollout", "sample", "final_distance_m", "safe_distance_cost",
              "min_obstacle_distance_m", "touched_obstacle", "finite")


def _measure_rows(conds: list[Condition], kind: str, n_per: int, measures: dict[str, list]) -> list[dict]:
    rows = []
    for b in range(len(conds) * n_per):
        c = conds[b // n_per]
        rows.append({"condition": c.name, "split": c.split, "index": c.index, "rollout": kind,
                     "sample": b % n_per if kind == "noisy" else None, **{k: v[b] for k, v in measures.items()}})
    return rows


@torch.no_grad()
def evaluate(comp, conds: list[Condition], samples: int, seed: int) -> tuple[list[dict], torch.Tensor, torch.Tensor | None]:
    """Rows of the noise-free rollout of every condition, then of its noisy ones (samples > 0);
    and the joint paths q [C, 1, T+1, n], [C, K, T+1, n] (None without noisy rollouts)."""
    ids = torch.tensor([c.cid for c in conds], dtype=torch.long)
    ro, dist = noise_free_rollouts(comp, ids)
    rows = _measure_rows(conds, "policy", 1, rollout_measures(comp, ro, dist))
    policy_q, noisy_q = ro.q[:, None], None
    if samples > 0:
        nro, ndist = noisy_rollouts(comp, ids, samples, seed)
        rows += _measure_rows(conds, "noisy", samples, rollout_measures(comp, nro, ndist))
        noisy_q = nro.q.view(len(conds), samples, *nro.q.shape[1:])
    return rows, policy_q, noisy_q


def run_evaluation(args: EvalArgs) -> tuple[Evaluation, Config]:
    """Check the arguments against the run, load and roll out: (the evaluation, the run's config)."""
    check_run_dir(args.run_dir)
    iteration, path = policy_file(args.run_dir, args.iteration)
    cfg = load_run_config(args.run_dir)
    comp = build_for_eval(cfg, load_policy_state(path))
    conds = select_conditions(comp, args.conditions)
    seed = cfg.seed if args.seed is None else args.seed
    rows, policy_q, noisy_q = evaluate(comp, conds, args.samples, seed)
    return Evaluation(args.run_dir, iteration, path, seed, args.samples, conds, rows, policy_q, noisy_q, comp), cfg


# ----------------------------------------------------------------------------------------------
# summaries and outputs
# ----------------------------------------------------------------------------------------------
def _mean(values: list) -> float:
    v = [x for x in values if x is not None and math.isfinite(x)]
    return sum(v) / len(v) if v else float("nan")


def condition_summary(ev: Evaluation) -> list[dict]:
    """Per condition: the noise-free rollout's measures and, with noisy rollouts, their means and
    how many touched the obstacle."""
    out = []
    for c in ev.conditions:
        mine = [r for r in ev.rows if r["condition"] == c.name]
        pol = next(r for r in mine if r["rollout"] == "policy")
        s = {"condition": c.name, "split": c.split, "index": c.index,
             **{k: pol[k] for k in ("final_distance_m", "safe_distance_cost", "min_obstacle_distance_m",
                                    "touched_obstacle", "finite")}}
        noisy = [r for r in mine if r["rollout"] == "noisy"]
        if noisy:
            s["noisy"] = {"n": len(noisy), "n_finite": sum(r["finite"] for r in noisy),
                          "final_distance_m_mean": _mean([r["final_distance_m"] for r in noisy]),
                          "safe_distance_cost_mean": _mean([r["safe_distance_cost"] for r in noisy]),
                          "n_touched": sum(bool(r["touched_obstacle"]) for r in noisy)}
        out.append(s)
    return out


def split_summary(ev: Evaluation) -> dict[str, dict]:
    """Per split: the mean over its conditions of the noise-free final distance (the loop's
    final_dist_train / final_dist_test) and safe-distance cost, and how many touched."""
    out = {}
    for split in sorted({c.split for c in ev.conditions}, key=SPLITS.index):
        pol = [r for r in ev.rows if r["split"] == split and r["rollout"] == "policy"]
        out[split] = {"n_conditions": len(pol), "final_distance_m_mean": _mean([r["final_distance_m"] for r in pol]),
                      "safe_distance_cost_mean": _mean([r["safe_distance_cost"] for r in pol]),
                      "n_touched": sum(bool(r["touched_obstacle"]) for r in pol)}
    return out


def _json_safe(obj):
    """NaN/Inf -> None (JSON has no NaN), recursively."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    return obj


def to_json(ev: Evaluation) -> dict:
    return _json_safe({
        "run_dir": str(ev.run_dir), "iteration": ev.iteration, "policy": str(ev.policy_path), "seed": ev.seed,
        "samples": ev.samples, "conditions": sorted({c.split for c in ev.conditions}, key=SPLITS.index),
        "noise_stream": EVAL_NOISE_STREAM, "splits": split_summary(ev), "per_condition": condition_summary(ev),
        "rollouts": ev.rows,
    })


def write_outputs(ev: Evaluation, out: Path) -> list[Path]:
    """eval.json and eval.csv (one row per rollout; empty cell for NaN / None) in out."""
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "eval.json", (json.dumps(to_json(ev), indent=2) + "\n").encode())

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=ROW_FIELDS)
    w.writeheader()
    for r in _json_safe(ev.rows):
        w.writerow(r)
    atomic_write_bytes(out / "eval.csv", buf.getvalue().encode())
    return [out / "eval.json", out / "eval.csv"]


def write_recording(ev: Evaluation, cfg: Config, out: Path) -> Path:
    """eval.rrd: the scene and every rollout's arm on the `iteration` (= the evaluated one) and
    `sim_time` timelines, through the training loop's `RolloutRecorder`."""
    comp, path = ev.comp, out / "eval.rrd"
    names = [c.name for c in ev.conditions]
    conds = [comp.task.conditions[c.cid] for c in ev.conditions]
    rec = RolloutRecorder(path, run_name=f"{ev.run_dir.name}-eval{ev.iteration:03d}", time_stride=cfg.record_stride,
                          robot=comp.robot)
    try:
        rec.log_scene(torch.stack([c.target_position for c in conds]).numpy(),
                      torch.stack([c.obstacle_position for c in conds]).numpy(),
                      comp.task.obstacle_radius, comp.task.obstacle_height, names)
        rec.log_rollouts(ev.iteration, names, arm_points(comp, ev.policy_q), cfg.task.dt, label="policy",
                         q=ev.policy_q)
        if ev.noisy_q is not None:
            rec.log_rollouts(ev.iteration, names, arm_points(comp, ev.noisy_q), cfg.task.dt, label="noisy",
                             q=ev.noisy_q)
    finally:
        rec.close()
    return path


def _cell(v, fmt: str = "{:.4f}") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    if isinstance(v, bool):
        return "yes" if v else "no"
    return fmt.format(v)


def format_table(ev: Evaluation) -> str:
    """One line per condition: the noise-free rollout, then the noisy rollouts' means."""
    noisy = ev.samples > 0
    head = f"{'condition':<10} {'final dist (m)':>14} {'safe cost':>10} {'touched':>8}"
    if noisy:
        head += f" | {'noisy dist (m)':>14} {'safe cost':>10} {'touched':>8}"
    lines = [f"{ev.run_dir}: iteration {ev.iteration} ({ev.policy_path.name}), "
             + (f"{ev.samples} noisy rollouts per condition (seed {ev.seed})" if noisy else "noise-free"),
             head, "-" * len(head)]
    for s in condition_summary(ev):
        line = (f"{s['condition']:<10} {_cell(s['final_distance_m']):>14} {_cell(s['safe_distance_cost']):>10} "
                f"{_cell(s['touched_obstacle']):>8}")
        if noisy:
            n = s["noisy"]
            line += (f" | {_cell(n['final_distance_m_mean']):>14} {_cell(n['safe_distance_cost_mean']):>10} "
                     f"{n['n_touched']:>4}/{n['n']:<3}")
        lines.append(line)
    for split, s in split_summary(ev).items():
        lines.append(f"{split + ' mean':<10} {_cell(s['final_distance_m_mean']):>14} "
                     f"{_cell(s['safe_distance_cost_mean']):>10} {s['n_touched']:>4}/{s['n_conditions']:<3}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """The command line; returns the exit status (0, or 2 after one line on stderr)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if wants_help(argv):
        print(help_text())
        return 0
    quiet_warp()
    try:
        args = parse_args(argv)
        ev, cfg = run_evaluation(args)
    except ConfigError as e:  # EvalError, or the run's config failing today's validation
        print(str(e), file=sys.stderr)
        return 2
    out = args.out if args.out is not None else args.run_dir / f"eval_iter{ev.iteration:03d}"
    written = write_outputs(ev, out)
    if cfg.record:
        written.append(write_recording(ev, cfg, out))
    if not cfg.algo.train_policy:
        print(f"note: this run trained no global policy (algo = {cfg.algo.name}); the network evaluated is "
              f"its untrained initialization", file=sys.stderr)
    print(format_table(ev))
    print("written: " + ", ".join(str(p) for p in written))
    return 0


if __name__ == "__main__":
    sys.exit(main())
