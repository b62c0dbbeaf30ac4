"""Learning speed over seeds: how many iterations (and seconds) until the policy reaches the target.

`python -m bench.learning [--seeds 0,1,2] [--jobs 1] [--out DIR] [--reuse] [--label NAME]
[--baseline-rev REV] [--baseline-overrides "k=v k=v"] -- OVERRIDES...`

Each seed is one fresh `python -m dgps.train OVERRIDES seed=S record=false figures=false
progress=false hydra.run.dir=OUT/<variant>/sS` process. From every run's metrics.csv it prints
per seed the first iteration at which the global policy's mean final distance on the training
conditions (final_dist_train) and the local controllers' samples' (sample_dist_train, where the
run writes it) is below 0.10 m and 0.05 m, how many seeds have every training condition's
samples below them (the largest sample_dist_c<i>), the last iteration's train and test distances and
the median seconds per iteration; over seeds the means with 95 % Student-t intervals and how
many seeds reach each threshold; the mean learning curve; and, with a baseline, both medians
side by side with their ratio (current / baseline: below 1 the current tree learns in fewer
iterations, ends closer or runs faster). OUT/learning.json holds every number and curve,
OUT/learning.png the curves, OUT/learning.txt the printed report.

Baseline (same seeds, runs alternating seed by seed, in ABBA order, so that load on this shared
machine hits both alike): `--baseline-rev REV` runs the same overrides in a temporary worktree
of that git revision; `--baseline-overrides "algo=dmdgps"` runs this tree with those overrides
replacing (or added to) the shared ones; both together run REV with the replaced overrides.

`--jobs K` runs K processes at once, each with its own Warp kernel cache
($WARP_CACHE_PATH/learning_job<k>, default .cache/warp/learning_job<k>, seeded with the main
cache's compiled modules before each run: `dgps.run.warp_cache`); each training process
already uses about two threads, so on a 2-core machine more than one job slows every
iteration. `--reuse` (with `--out` of an earlier run) keeps the runs whose metrics.csv already
has the requested number of iterations; every other run starts afresh (its directory is
cleared, since dgps.train would otherwise resume from the checkpoint in it).

Exit status: 0; 1 when a run failed (its row says why, the rest is reported as usual); 2 for a
bad argument.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import csv
import json
import math
import os
import queue
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from contextlib import nullcontext
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

from bench.worktree import WorktreeError, revision_tree
from dgps.run.run_io import read_metrics_columns
from dgps.run.warp_cache import seed_cache
from dgps.tools.stats import first_iteration_below, t_interval

ROOT = Path(__file__).resolve().parents[1]
THRESHOLDS = (0.10, 0.05)  # metres
CURVE_STEP = 5
CURVES = ("final_dist_train", "final_dist_test", "sample_dist_train")
RECORD = "bench_run.json"  # what produced a run directory (checked by --reuse)
# keys this benchmark sets itself on every run's command line
OWN_KEYS = ("seed", "record", "figures", "progress", "hydra.run.dir", "resume")


# ---------------------------------------------------------------- metrics.csv columns -> curves
# a run's table: dgps.run.run_io.read_metrics_columns, {column: float array [rows]}, NaN for an
# empty or text cell


def n_rows(table: dict[str, np.ndarray]) -> int:
    return max((len(v) for v in table.values()), default=0)


def by_iteration(table: dict[str, np.ndarray], name: str) -> np.ndarray:
    """Column `name` indexed by the `iteration` column (row order where that is missing):
    entry k is iteration k's value, NaN where the cell is empty, the row or the column absent."""
    n = n_rows(table)
    it = table.get("iteration")
    if it is None or not np.isfinite(it).any():
        it = np.arange(n, dtype=float)
    ok = np.isfinite(it) & (it >= 0)
    idx = it[ok].astype(int)
    out = np.full(int(idx.max()) + 1 if len(idx) else 0, math.nan)
    col = table.get(name)
    if col is not None and len(idx):
        out[idx] = col[ok]
    return out


def worst_condition_curve(table: dict[str, np.ndarray]) -> np.ndarray | None:
    """Per iteration, the largest of the training conditions' mean sample distances
    (sample_dist_c<i>): below a threshold exactly when every condition's samples are. NaN where
    a condition has no value; None when the run wrote no per-condition columns."""
    names = sorted(k for k in table if re.fullmatch(r"sample_dist_c\d+", k))
    if not names:
        return None
    cols = np.stack([by_iteration(table, k) for k in names])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        worst = np.max(cols, axis=0)  # NaN in any condition gives NaN: not "every condition below"
    return worst


def _finite(v) -> bool:
    return v is not None and isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v)


def seed_stats(table: dict[str, np.ndarray], thresholds=THRESHOLDS) -> dict:
    """One run's numbers: iterations, first iteration below each threshold for the global policy
    ("global") and the local samples ("samples"); None instead of the thresholds' dict where the
    run has no value of that column at all (absent, or empty as without a global policy);
    the last iteration's distances, the median seconds per iteration (iteration 0, which also
    trains the initial policy and compiles kernels, left out when there are later ones)."""
    train, test, samples = (by_iteration(table, c) for c in CURVES)
    worst = worst_condition_curve(table)
    sec = by_iteration(table, "seconds_iteration")
    n = len(train)
    later = sec[1:] if n > 1 else sec
    has_global, has_samples = np.isfinite(train).any(), np.isfinite(samples).any()
    has_worst = worst is not None and np.isfinite(worst).any()

    def firsts(curve):  # the curves are indexed by iteration (by_iteration); "below" is strict
        return {f"{t:.2f}": first_iteration_below(curve, t) for t in thresholds}

    return {
        "iterations": int(np.isfinite(table.get("iteration", np.arange(n_rows(table), dtype=float))).sum()),
        "reach": {
            "global": firsts(train) if has_global else None,
            "samples": firsts(samples) if has_samples else None,
            "samples_every": firsts(worst) if has_worst else None,
        },
        "final_dist_train": float(train[-1]) if n else math.nan,
        "final_dist_test": float(test[-1]) if n else math.nan,
        "sample_dist_train": float(samples[-1]) if n else math.nan,
        "median_seconds_iteration": float(np.nanmedian(later)) if np.isfinite(later).any() else math.nan,
        "first_seconds_iteration": float(sec[0]) if n else math.nan,
    }


def seed_interval(values) -> dict:
    """learning.json's interval over seeds of the finite values (`dgps.tools.stats.t_interval`, 95 %):
    {n, mean, half, lo, hi}, NaN where undefined (mean for no value, the rest for fewer than two)."""
    iv = t_interval(values)
    mean = math.nan if iv.mean is None else iv.mean
    half = math.nan if iv.half_width is None else iv.half_width
    return {"n": iv.n, "mean": mean, "half": half, "lo": mean - half, "hi": mean + half}


def count_reached(firsts) -> tuple[int, int]:
    """(k, n): k of the n seeds reached the threshold (a first iteration that is not None)."""
    firsts = list(firsts)
    return sum(f is not None for f in firsts), len(firsts)


def _nanstat(fn, stack: np.ndarray) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns stay NaN
        return fn(stack, axis=0)


def mean_curves(tables: list[dict[str, np.ndarray]]) -> dict[str, dict[str, list]]:
    """{curve: {mean, min, max, n}} over seeds, per iteration (NaN where no seed has a value)."""
    out = {}
    for name in CURVES:
        cols = [by_iteration(t, name) for t in tables]
        L = max((len(c) for c in cols), default=0)
        stack = np.full((max(len(cols), 1), L), math.nan)
        for i, c in enumerate(cols):
            stack[i, : len(c)] = c
        out[name] = {"mean": _nanstat(np.nanmean, stack), "min": _nanstat(np.nanmin, stack),
                     "max": _nanstat(np.nanmax, stack), "n": np.isfinite(stack).sum(0)}
    return out


# ---------------------------------------------------------------- runs and variants


@dataclass
class RunResult:
    seed: int
    status: str  # "ok", "reused" or "failed"
    run_dir: str = ""
    table: dict | None = None
    returncode: int | None = None
    error: str = ""  # failed: why, with the stderr tail
    wall_seconds: float = math.nan


@dataclass
class Variant:
    name: str  # directory name and table label
    description: str
    tree: Path
    overrides: list[str]
    rev: str = ""
    runs: list[RunResult] = field(default_factory=list)


def summarize_variant(runs: list[RunResult], thresholds=THRESHOLDS) -> dict:
    """Per seed numbers of the runs that finished, their t-intervals, k-of-n counts and mean curves."""
    good = [r for r in runs if r.status != "failed" and r.table is not None]
    per_seed = {r.seed: seed_stats(r.table, thresholds) for r in good}
    st = list(per_seed.values())
    keys = [f"{t:.2f}" for t in thresholds]
    return {
        "per_seed": per_seed,
        "failed": [r.seed for r in runs if r.status == "failed" or r.table is None],
        "intervals": {k: seed_interval(s[k] for s in st)
                      for k in ("final_dist_train", "final_dist_test", "sample_dist_train",
                                "median_seconds_iteration")},
        # k of n seeds (a seed without values of a column where others have them: not reached);
        # None where no seed has any value of that column
        "reached": {kind: ({k: count_reached((s["reach"][kind] or {}).get(k) for s in st) for k in keys}
                           if any(s["reach"][kind] is not None for s in st) else None)
                    for kind in ("global", "samples", "samples_every")},
        "curves": mean_curves([r.table for r in good]),
    }


# ---------------------------------------------------------------- formatting


def format_table(headers: list[str], rows: list[list[str]]) -> str:
    """A Markdown table padded to aligned columns (first column left, the others right)."""
    cells = [list(map(str, headers))] + [list(map(str, r)) for r in rows]
    w = [max(len(r[i]) for r in cells) for i in range(len(headers))]

    def line(r):
        return "| " + " | ".join(c.ljust(w[i]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(r)) + " |"

    sep = "|" + "|".join("-" * (w[i] + 2) for i in range(len(headers))) + "|"
    return "\n".join([line(cells[0]), sep] + [line(r) for r in cells[1:]])


def fmt(v, spec: str = ".3f") -> str:
    return format(v, spec) if _finite(v) else "n/a"


def fmt_first(v) -> str:
    return "never" if v is None else str(v)


def fmt_interval(iv: dict, spec: str = ".3f") -> str:
    if iv["n"] == 0:
        return "n/a"
    if iv["n"] < 2:
        return f"{fmt(iv['mean'], spec)} (1 seed)"
    return f"{fmt(iv['mean'], spec)} [{fmt(iv['lo'], spec)}, {fmt(iv['hi'], spec)}]"


def curve_iterations(n: int, step: int = CURVE_STEP) -> list[int]:
    """0, step, 2 step, ... and the last of n iterations."""
    return sorted(set(range(0, n, step)) | ({n - 1} if n else set()))


def _reach_cells(s: dict, kind: str, keys) -> list[str]:
    r = s["reach"][kind]
    return ["n/a" if r is None else fmt_first(r[k]) for k in keys]


def format_variant(v: Variant, summary: dict, thresholds=THRESHOLDS) -> str:
    """Per-seed table (failed runs with their stderr tail), intervals over seeds, k-of-n counts."""
    keys = [f"{t:.2f}" for t in thresholds]
    heads = (["seed", "status", "iterations"] + [f"global < {k} m" for k in keys]
             + [f"samples < {k} m" for k in keys]
             + ["final train [m]", "final test [m]", "final samples [m]", "median s/iter", "wall [s]"])
    rows, errors = [], []
    for r in sorted(v.runs, key=lambda r: r.seed):
        s = summary["per_seed"].get(r.seed)
        if s is None:
            why = f"failed (exit {r.returncode})" if r.returncode is not None else "failed"
            rows.append([str(r.seed), why] + ["-"] * (len(heads) - 2))
            errors.append(f"  seed {r.seed}: {why}: {r.error.strip() or '(no output)'}".replace("\n", "\n    "))
            continue
        rows.append([str(r.seed), r.status, str(s["iterations"])] + _reach_cells(s, "global", keys)
                    + _reach_cells(s, "samples", keys)
                    + [fmt(s["final_dist_train"]), fmt(s["final_dist_test"]), fmt(s["sample_dist_train"]),
                       fmt(s["median_seconds_iteration"], ".2f"), fmt(r.wall_seconds, ".1f")])
    n_ok = len(summary["per_seed"])
    out = [f"## {v.name}: {v.description}", "", format_table(heads, rows)]
    if errors:
        out += ["", "failed runs (stderr tail):", *errors]
    iv = summary["intervals"]
    out += ["", f"over {n_ok} seed(s) that finished: mean [95 % Student-t interval]", "",
            format_table(["final train [m]", "final test [m]", "final samples [m]", "median s/iter"],
                         [[fmt_interval(iv["final_dist_train"]), fmt_interval(iv["final_dist_test"]),
                           fmt_interval(iv["sample_dist_train"]),
                           fmt_interval(iv["median_seconds_iteration"], ".2f")]]),
            ""]
    reach_rows = []
    for kind, label in (("global", "global policy (final_dist_train)"), ("samples", "local samples (sample_dist_train)"),
                        ("samples_every", "every condition's samples (max of sample_dist_c<i>)")):
        c = summary["reached"].get(kind)
        reach_rows.append([label] + (["n/a (no values)"] * len(keys) if c is None
                                     else [f"{c[k][0]} of {c[k][1]} seeds" for k in keys]))
    out.append(format_table(["reaches"] + [f"< {k} m" for k in keys], reach_rows))
    return "\n".join(out)


def format_curves(variants: list[Variant], summaries: list[dict], step: int = CURVE_STEP) -> str:
    """Mean over seeds of final_dist_train / final_dist_test / sample_dist_train at 0, step, ..., last."""
    n = max((len(s["curves"]["final_dist_train"]["mean"]) for s in summaries), default=0)
    heads = ["iteration"]
    for v in variants:
        heads += [f"{v.name} train", f"{v.name} test", f"{v.name} samples"]
    rows = []
    for k in curve_iterations(n, step):
        row = [str(k)]
        for s in summaries:
            for c in CURVES:
                m = s["curves"][c]["mean"]
                row.append(fmt(m[k]) if k < len(m) else "-")
        rows.append(row)
    return ("learning curve: mean over seeds of the final end-effector distance [m] (train / test: global "
            "policy; samples: local controllers, train)\n\n" + format_table(heads, rows))


def _median(values) -> float:
    v = [math.inf if x is None else x for x in values]
    v = [x for x in v if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return float(np.median(v)) if v else math.nan


def format_comparison(cur: Variant, cs: dict, base: Variant, bs: dict, thresholds=THRESHOLDS) -> str:
    """Medians over seeds side by side and current / baseline (never = infinitely many iterations)."""
    keys = [f"{t:.2f}" for t in thresholds]
    metrics = []
    for kind in ("global", "samples"):
        for k in keys:
            metrics.append((f"iterations to {kind} < {k} m",
                            lambda s, kind=kind, k=k: (s["reach"][kind] or {}).get(k, math.nan), "d"))
    metrics += [("final train [m]", lambda s: s["final_dist_train"], ".3f"),
                ("final test [m]", lambda s: s["final_dist_test"], ".3f"),
                ("final samples [m]", lambda s: s["sample_dist_train"], ".3f"),
                ("s / iteration", lambda s: s["median_seconds_iteration"], ".2f")]
    rows = []
    for label, get, spec in metrics:
        mc = _median(get(s) for s in cs["per_seed"].values())
        mb = _median(get(s) for s in bs["per_seed"].values())

        def show(m):
            if m == math.inf:
                return "never"
            return fmt(m, "g" if spec == "d" else spec)

        ratio = f"{mc / mb:.2f}" if _finite(mc) and _finite(mb) and mb > 0 else "-"
        rows.append([label, show(mb), show(mc), ratio])
    return (f"side by side: medians over seeds; ratio = {cur.name} / {base.name} (below 1: fewer iterations, "
            f"closer, faster)\n\n" + format_table(["median over seeds", base.name, cur.name, "ratio"], rows))


def format_report(variants: list[Variant], summaries: list[dict], thresholds=THRESHOLDS,
                  step: int = CURVE_STEP) -> str:
    """Every variant's tables, the learning curves and (with two variants) the side-by-side table."""
    parts = [format_variant(v, s, thresholds) for v, s in zip(variants, summaries)]
    parts.append(format_curves(variants, summaries, step))
    if len(variants) == 2:
        parts.append(format_comparison(variants[0], summaries[0], variants[1], summaries[1], thresholds))
    return "\n\n".join(parts) + "\n"


# ---------------------------------------------------------------- overrides and arguments


def override_key(ov: str) -> str:
    """'+a.b=1' -> 'a.b'; '~x' -> 'x'."""
    return ov.split("=", 1)[0].strip().lstrip("+~")


def merge_overrides(base: list[str], extra: list[str]) -> list[str]:
    """base with every key that extra sets replaced by extra's value (extra's order kept at the end)."""
    keys = {override_key(o) for o in extra}
    return [o for o in base if override_key(o) not in keys] + list(extra)


def check_overrides(ovs: list[str], what: str) -> str | None:
    """The error message for overrides this benchmark cannot pass on, or None."""
    for o in ovs:
        if o.startswith("-"):
            return f"{what}: {o!r} is not a Hydra override (options go before '--', e.g. --seeds 0,1 -- algo=mdgps)"
        if "=" not in o and not o.startswith("~"):
            return f"{what}: {o!r} is not a Hydra override of the form key=value"
        if override_key(o) in OWN_KEYS:
            return (f"{what}: {override_key(o)!r} is set by the benchmark itself "
                    f"(seeds: --seeds, run directories: --out)")
    return None


def parse_seeds(text: str) -> list[int]:
    """'0,1,2' or '0-4' or '0-2,7' -> list of distinct ints in the given order."""
    out = []
    for part in text.split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise ValueError(f"{part!r} is not a seed (give e.g. 0,1,2 or 0-4)")
        a, b = int(m[1]), int(m[2] or m[1])
        if b < a:
            raise ValueError(f"{part!r}: empty range")
        out += [s for s in range(a, b + 1) if s not in out]
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m bench.learning", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="example: python -m bench.learning --seeds 0,1,2 --baseline-rev HEAD~1 -- algo=mdgps iterations=25")
    ap.add_argument("--seeds", default="0,1,2", help="comma list or ranges of seeds (default 0,1,2)")
    ap.add_argument("--jobs", type=int, default=1, help="training processes at once (default 1)")
    ap.add_argument("--out", default=None, help="output directory (default runs/bench_learning/<timestamp>)")
    ap.add_argument("--baseline-rev", default=None,
                    help="git revision run side by side with the same overrides (temporary worktree)")
    ap.add_argument("--baseline-overrides", default=None, metavar='"K=V K=V"',
                    help="Hydra overrides of the baseline (replace the shared overrides of the same keys); "
                         "without --baseline-rev the baseline is this tree")
    ap.add_argument("--label", default="current", help="name of this tree's variant (default current)")
    ap.add_argument("--reuse", action="store_true",
                    help="keep runs in --out whose metrics.csv already has the requested iterations")
    ap.add_argument("overrides", nargs="*", metavar="OVERRIDES",
                    help="Hydra overrides of dgps.train after '--', e.g. algo=mdgps iterations=25")
    return ap


def parse_args(argv=None) -> argparse.Namespace:
    """Arguments, checked; exits with status 2 and a one-line message on a bad one."""
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        args.seed_list = parse_seeds(args.seeds)
    except ValueError as e:
        ap.error(f"--seeds: {e}")
    if args.jobs < 1:
        ap.error(f"--jobs: must be >= 1, got {args.jobs}")
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", args.label) or args.label == "baseline":
        ap.error(f"--label: {args.label!r} must be a plain directory name (letters, digits, _ . -) other "
                 f"than 'baseline'")
    if args.reuse and args.out is None:
        ap.error("--reuse: needs --out DIR of an earlier run (the default output directory is new each time)")
    try:
        args.baseline_list = None if args.baseline_overrides is None else shlex.split(args.baseline_overrides)
    except ValueError as e:
        ap.error(f"--baseline-overrides: {e}")
    for ovs, what in ((args.overrides, "overrides"), (args.baseline_list or [], "--baseline-overrides")):
        msg = check_overrides(ovs, what)
        if msg:
            ap.error(msg)
    return args


# ---------------------------------------------------------------- the machine and the trees


def _git(tree: Path, *a: str) -> str:
    p = subprocess.run(["git", *a], cwd=tree, capture_output=True, text=True)
    return p.stdout.strip() if p.returncode == 0 else ""


def tree_revision(tree: Path) -> str:
    """Short hash of HEAD, with a note where tracked files differ from it."""
    rev = _git(tree, "rev-parse", "--short", "HEAD") or "unknown revision"
    if _git(tree, "status", "--porcelain", "--untracked-files=no"):
        rev += " + uncommitted changes"
    return rev


def device_lines(training_device: str) -> list[str]:
    cpu = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        from importlib.metadata import version
        torch_v = version("torch")
    except Exception:  # noqa: BLE001 - only for the header
        torch_v = "unknown"
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    line = (f"# bench.learning on CPU {cpu}, {os.cpu_count()} cores ({usable} usable), torch {torch_v}, "
            f"training device {training_device}")
    if training_device.startswith("cuda"):
        try:
            import torch
            line += f" ({torch.cuda.get_device_name()})"
        except Exception:  # noqa: BLE001
            pass
    return [line]


def config_default(tree: Path, key: str):
    """A top-level value of tree/conf/config.yaml (None where it cannot be read)."""
    try:
        import yaml
        return yaml.safe_load((tree / "conf" / "config.yaml").read_text()).get(key)
    except Exception:  # noqa: BLE001
        return None


def effective(overrides: list[str], tree: Path, key: str):
    """The value of `key` a run gets: the last override of it, else the tree's conf/config.yaml."""
    for o in reversed(overrides):
        if "=" in o and override_key(o) == key:
            return o.split("=", 1)[1].strip().strip("'\"")
    return config_default(tree, key)


def _hydra_value(path: Path) -> str:
    s = str(path)
    return s if re.fullmatch(r"[\w/.\-+@%]+", s) else "'" + s.replace("\\", "\\\\").replace("'", "\\'") + "'"


# ---------------------------------------------------------------- running


@dataclass
class Job:
    variant: Variant
    seed: int
    run_dir: Path

    def command(self) -> list[str]:
        return [sys.executable, "-m", "dgps.train", *self.variant.overrides, f"seed={self.seed}",
                "record=false", "figures=false", "progress=false", f"hydra.run.dir={_hydra_value(self.run_dir)}"]

    def record(self) -> dict:
        return {"overrides": self.variant.overrides, "seed": self.seed, "rev": self.variant.rev}


def reusable(job: Job, requested: int | None) -> dict | None:
    """The run's table if its metrics.csv has `requested` iterations and it was made by the same
    overrides, seed and revision (where it says); else None."""
    metrics = job.run_dir / "metrics.csv"
    if requested is None or not metrics.is_file():
        return None
    rec = job.run_dir / RECORD
    if rec.is_file():
        try:
            if json.loads(rec.read_text()) != job.record():
                return None
        except ValueError:
            return None
    try:
        table = read_metrics_columns(metrics)
    except (OSError, csv.Error):
        return None
    return table if n_rows(table) >= requested else None


def tail(path: Path, lines: int = 15, chars: int = 3000) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return ""
    return "\n".join(text.rstrip().splitlines()[-lines:])[-chars:]


class Runner:
    """Runs jobs, `n_jobs` at a time, each process with the Warp cache of the slot it holds."""

    def __init__(self, n_jobs: int, cache_base: Path):
        self.n_jobs = n_jobs
        self.cache_base = Path(cache_base)
        self.slots: queue.Queue[int] = queue.Queue()
        for k in range(n_jobs):
            self.slots.put(k)
        self.procs: set[subprocess.Popen] = set()
        self.lock = threading.Lock()
        self.stopping = threading.Event()

    def cache_dir(self, slot: int) -> Path:
        return self.cache_base / f"learning_job{slot}"

    def run_one(self, job: Job) -> RunResult:
        d = job.run_dir
        if d.exists() and any(d.iterdir()):
            if not any((d / m).exists() for m in (RECORD, "metrics.csv", ".hydra", "checkpoints")):
                return RunResult(job.seed, "failed", str(d), error=f"{d} exists and is not a run directory; not touched")
            shutil.rmtree(d)  # a fresh run: dgps.train would resume from a checkpoint left there
        d.mkdir(parents=True, exist_ok=True)
        (d / RECORD).write_text(json.dumps(job.record()))
        slot = self.slots.get()
        try:
            if self.stopping.is_set():
                return RunResult(job.seed, "failed", str(d), error="not started (interrupted)")
            # the slot's own cache, holding the main cache's modules: a job compiles only what it lacks
            seed_cache(self.cache_base, self.cache_dir(slot))
            env = dict(os.environ, PYTHONPATH=str(job.variant.tree), PYTHONHASHSEED="0",
                       WARP_CACHE_PATH=str(self.cache_dir(slot)))
            t0 = time.perf_counter()
            with open(d / "bench_stdout.txt", "w") as so, open(d / "bench_stderr.txt", "w") as se:
                p = subprocess.Popen(job.command(), cwd=job.variant.tree, env=env, stdout=so, stderr=se,
                                     stdin=subprocess.DEVNULL)
                with self.lock:
                    self.procs.add(p)
                try:
                    rc = p.wait()
                finally:
                    with self.lock:
                        self.procs.discard(p)
            wall = time.perf_counter() - t0
        finally:
            self.slots.put(slot)
        if rc != 0:
            return RunResult(job.seed, "failed", str(d), returncode=rc, wall_seconds=wall,
                             error=tail(d / "bench_stderr.txt") or tail(d / "bench_stdout.txt"))
        try:
            table = read_metrics_columns(d / "metrics.csv")
        except (OSError, csv.Error) as e:
            return RunResult(job.seed, "failed", str(d), returncode=rc, wall_seconds=wall,
                             error=f"no readable metrics.csv ({e})")
        return RunResult(job.seed, "ok", str(d), table=table, returncode=rc, wall_seconds=wall)

    def run(self, jobs: list[Job], requested: dict[str, int | None], reuse: bool,
            progress: bool = True) -> list[RunResult]:
        """Results in the jobs' order; reused runs first counted, the rest started in order."""
        from tqdm import tqdm

        results: dict[int, RunResult] = {}
        todo = []
        for i, job in enumerate(jobs):
            table = reusable(job, requested.get(job.variant.name)) if reuse else None
            if table is not None:
                results[i] = RunResult(job.seed, "reused", str(job.run_dir), table=table, returncode=0)
            else:
                todo.append(i)
        bar = tqdm(total=len(jobs), desc="bench.learning runs", unit="run", disable=not progress,
                   initial=len(results), dynamic_ncols=True)
        if results:
            bar.write(f"reusing {len(results)} finished run(s) in {jobs[0].run_dir.parent.parent}")
        pool = concurrent.futures.ThreadPoolExecutor(max_workers=self.n_jobs)
        try:
            futs = {pool.submit(self.run_one, jobs[i]): i for i in todo}
            for fut in concurrent.futures.as_completed(futs):
                i = futs[fut]
                r = results[i] = fut.result()
                job = jobs[i]
                if r.status == "failed":
                    bar.write(f"{job.variant.name} seed {job.seed}: FAILED (exit {r.returncode}); stderr tail in the "
                              f"report below and in {job.run_dir / 'bench_stderr.txt'}")
                else:
                    s = seed_stats(r.table)
                    bar.write(f"{job.variant.name} seed {job.seed}: {s['iterations']} iterations in "
                              f"{r.wall_seconds:.0f} s; final train distance [m]: global policy "
                              f"{fmt(s['final_dist_train'])}, samples {fmt(s['sample_dist_train'])}")
                bar.update(1)
        except BaseException:
            self.stopping.set()
            with self.lock:
                for p in self.procs:
                    p.terminate()
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        finally:
            bar.close()
        pool.shutdown(wait=True)
        return [results[i] for i in range(len(jobs))]


def interleave(variants: list[Variant], seeds: list[int], out: Path) -> list[Job]:
    """Seed by seed, the variants alternating in ABBA order (A B, B A, A B, ...)."""
    jobs = []
    for i, s in enumerate(seeds):
        order = variants if i % 2 == 0 else variants[::-1]
        jobs += [Job(v, s, out / v.name / f"s{s}") for v in order]
    return jobs


# ---------------------------------------------------------------- outputs


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def write_json(path: Path, header: list[str], variants: list[Variant], summaries: list[dict]) -> None:
    doc = {"header": header, "thresholds_m": list(THRESHOLDS), "variants": []}
    for v, s in zip(variants, summaries):
        doc["variants"].append({
            "name": v.name, "description": v.description, "tree": str(v.tree), "revision": v.rev,
            "overrides": v.overrides,
            "runs": [{"seed": r.seed, "status": r.status, "run_dir": r.run_dir, "returncode": r.returncode,
                      "wall_seconds": r.wall_seconds, "error": r.error,
                      **({"curves": {c: by_iteration(r.table, c) for c in CURVES if c in r.table},
                          "seconds_iteration": by_iteration(r.table, "seconds_iteration")}
                         if r.table is not None else {})} for r in v.runs],
            "summary": s})
    path.write_text(json.dumps(_jsonable(doc), indent=1) + "\n")


def plot(path: Path, variants: list[Variant], summaries: list[dict], title: str) -> None:
    """Train distance per iteration: global policy solid, local samples dashed; mean over seeds,
    shaded min-max band; log y; the thresholds as horizontal lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullFormatter

    fig, ax = plt.subplots(figsize=(8, 5))
    drawn = False
    for j, (v, s) in enumerate(zip(variants, summaries)):
        color = f"C{j}"
        n = len(s["per_seed"])
        for c, style, what in (("final_dist_train", "-", "global policy"), ("sample_dist_train", "--", "local samples")):
            cu = s["curves"][c]
            x = np.arange(len(cu["mean"]))
            mean = np.where(cu["mean"] > 0, cu["mean"], np.nan)
            if not np.isfinite(mean).any():
                continue
            ax.plot(x, mean, style, color=color, label=f"{v.name}: {what} (mean of {n} seed{'s' * (n != 1)})")
            lo, hi = np.where(cu["min"] > 0, cu["min"], np.nan), np.where(cu["max"] > 0, cu["max"], np.nan)
            ax.fill_between(x, lo, hi, color=color, alpha=0.12 if style == "-" else 0.07, linewidth=0)
            drawn = True
    for t, style in zip(THRESHOLDS, (":", "-.")):
        ax.axhline(t, color="0.4", linestyle=style, linewidth=1, label=f"{t:.2f} m")
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("iteration")
    ax.set_ylabel("final end-effector distance, train conditions [m]\n(mean over seeds, shaded: min-max)")
    ax.set_title(title + ("" if drawn else " (no finite distances)"), fontsize=9)
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# ---------------------------------------------------------------- main


def main(argv=None) -> int:
    args = parse_args(argv)
    stamp = datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    out = Path(args.out).resolve() if args.out else ROOT / "runs" / "bench_learning" / stamp
    cache_base = Path(os.environ.get("WARP_CACHE_PATH") or ROOT / ".cache" / "warp")
    shared = list(args.overrides)
    rev = tree_revision(ROOT)
    variants = [Variant(args.label, f"this tree at {rev}", ROOT, shared, rev)]
    base_rev = None
    if args.baseline_rev is not None:
        base_rev = _git(ROOT, "rev-parse", "--verify", "--quiet", f"{args.baseline_rev}^{{commit}}")
        if not base_rev:
            build_parser().error(f"--baseline-rev: {args.baseline_rev!r} is not a commit of {ROOT}")
    if args.baseline_rev is not None or args.baseline_list is not None:
        b_ov = merge_overrides(shared, args.baseline_list or [])
        desc = (f"revision {args.baseline_rev} = {base_rev[:9]} (temporary worktree)" if base_rev
                else f"this tree at {rev}")
        if args.baseline_list is not None:
            desc += " with " + (" ".join(args.baseline_list) or "the same overrides")
        variants.append(Variant("baseline", desc, ROOT, b_ov, base_rev[:9] if base_rev else variants[0].rev))

    dev = effective(shared, ROOT, "device") or "cpu"
    header = device_lines(str(dev))
    for v in variants:
        header.append(f"# {v.name}: {v.description}; overrides: {' '.join(v.overrides) or '(none)'}")
    header.append(f"# seeds {','.join(map(str, args.seed_list))}; {args.jobs} process(es) at once"
                  + (" (timings share the cores)" if args.jobs > 1 else "")
                  + f"; output {out}")
    print("\n".join(header), flush=True)

    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="dgps-bench-learning-"))
    tree = revision_tree(ROOT, base_rev, tmp) if base_rev else nullcontext(None)
    try:
        with tree as worktree:
            if worktree is not None:
                variants[1].tree = worktree
            requested = {}
            for v in variants:
                it = effective(v.overrides, v.tree, "iterations")
                try:
                    requested[v.name] = int(it)
                except (TypeError, ValueError):
                    requested[v.name] = None
            jobs = interleave(variants, args.seed_list, out)
            results = Runner(args.jobs, cache_base).run(jobs, requested, args.reuse)
    except WorktreeError as e:
        print(f"bench.learning: {e}", file=sys.stderr)
        return 2
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for job, r in zip(jobs, results):
        job.variant.runs.append(r)
    for v in variants:
        v.runs.sort(key=lambda r: args.seed_list.index(r.seed))
    summaries = [summarize_variant(v.runs) for v in variants]
    report = format_report(variants, summaries)
    print("\n" + report, end="")
    (out / "learning.txt").write_text("\n".join(header) + "\n\n" + report)
    write_json(out / "learning.json", header, variants, summaries)
    title = f"bench.learning: {' '.join(shared) or 'default config'}"
    if len(variants) == 2:
        title += f"\n{variants[0].name} ({variants[0].rev}) vs baseline: {variants[1].description}"
    plot(out / "learning.png", variants, summaries, title)
    print(f"\nwrote {out / 'learning.txt'}, {out / 'learning.json'}, {out / 'learning.png'}")
    failed = sum(r.status == "failed" for r in results)
    if failed:
        print(f"{failed} of {len(results)} runs failed (see the tables above)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
