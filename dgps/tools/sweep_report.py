"""Sweep figures and summary: `python -m dgps.tools.sweep_report <multirun dir> [--out DIR]`.

Reads every run of a Hydra multirun (each folder with metrics.csv + config_resolved.yaml), groups
runs by (task, variant, dynamics), aggregates over seeds and writes
- the paper's figures (mean and 95 % Student-t interval over seeds, per iteration):
  fig2_drop_worst_<task>.png   MDGPS vs "MDGPS no k/N worst": final distance and safe cost;
  fig3_safe_cost_<task>.png    safe cost of MDGPS, B-MDGPS, D-MDGPS (fig6_... for arm7);
  fig4_final_distance_<task>.png  final distance, train and test (fig7_... for arm7);
  fitted_vs_analytic_<task>.png   safe cost, final distance, seconds per iteration;
  paired_<task>.png            each variant's per-seed differences from MDGPS on shared seeds
                               (cumulative safe cost in % of MDGPS's mean with the equivalence
                               margin, touching samples, iterations to 0.1 m), mean and bootstrap 95 %;
  (a suffix _<dynamics> when the dynamics is not "fitted");
- summary.json (per-group statistics, paired comparison of every variant against MDGPS on shared seeds, and analytic vs fitted
  dynamics of a variant run with both) and summary.md.

Conventions (also in summary.json["conventions"]):
- incomplete runs: a group is cut to the common prefix of its runs' iterations (the shortest run),
  so every seed contributes the same iterations; runs shorter than the longest are listed under
  "truncated_runs". `--drop-incomplete` instead drops those runs. Runs with no rows are excluded.
- "iterations to 0.1 m": the first value of the `iteration` column whose final distance is
  <= 0.1 m (0-based). A run that never gets there counts in n_never_reached and is left out of
  the mean/interval (which are then over the runs that did reach it).
- interval: mean +- t_{0.975, n-1} * s / sqrt(n), s the sample std (ddof 1); null for one seed.
- paired: seeds present in both D-MDGPS and MDGPS of the same task and dynamics, both cut to the
  shorter of the two groups' iteration counts; difference = D-MDGPS - MDGPS; two-sided paired
  t-test (scipy.stats.ttest_rel) and a percentile bootstrap of the mean difference. Learning
  speed is paired as "iterations to 0.1 m / 0.05 m (train), censored": a run that never gets
  there counts as the number of iterations compared, a lower bound, so no seed leaves the pair.
- the paper's iteration-3 mechanism (MECHANISM_ITERATION, the 0-based `iteration` value 3):
  "safe_cost_from_3" is the cumulative safe cost of the iterations >= 3 (per group and paired);
  summary.json["mechanism"] pairs every variant with MDGPS on whether its b sample at iteration 3
  is the least safe (b_least_safe_frac, n_b_touch, b_safe_share of algo.safety_metrics runs) and
  whether the safe cost of the next iteration falls relative to MDGPS: per seed
  (safe[4] - safe[3]) of the variant minus that of MDGPS, tested as the paired metrics.
- variants: algo.multiplier_order, algo.rank_by and algo.dual_solver other than their defaults
  name a variant of their own ("D-MDGPS [authors order, safety ranking]"); MDGPS, which has
  neither g nor b, keeps its name.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from dgps.run.run_io import metrics_columns, read_metrics
from dgps.tools.stats import first_iteration_below, paired_equivalence, t_half_width, t_interval

THRESHOLD_M = 0.1
THRESHOLD_PRECISE_M = 0.05  # the learning targets' tighter threshold (bench.learning)
N_BOOTSTRAP = 10000
BOOTSTRAP_SEED = 0
VARIANT_NAMES = {"mdgps": "MDGPS", "bmdgps": "B-MDGPS", "dmdgps": "D-MDGPS", "gmdgps": "G-MDGPS"}
MAIN_VARIANTS = ("MDGPS", "B-MDGPS", "D-MDGPS")
# Paper figure numbers per task: (safe cost, final distance); Fig. 2 exists for planar3 only.
FIG_NUMBERS = {"planar3": {"drop": "fig2", "safe": "fig3", "dist": "fig4"},
               "planar3_authors": {"drop": "fig2", "safe": "fig3", "dist": "fig4"},  # the paper's planar figures
               "arm7": {"drop": "drop_worst", "safe": "fig6", "dist": "fig7"}}
SUFFIX_NAMES = {"drop": "drop_worst", "safe": "safe_cost", "dist": "final_distance"}
# the dual solver's default relative tolerance (dgps.lqg.dual.KL_TOL; not imported, so that this
# module needs no torch); runs solved to another algo.kl_tol are variants of their own
KL_TOL = 0.1
# the paper's Fig. 3 mechanism: MDGPS's safe cost peaks at iteration 3; the 0-based `iteration`
# value from which "safe_cost_from_3" sums and at which the mechanism test looks at b
MECHANISM_ITERATION = 3
# the defaults of the authors' options (conf/config.yaml); another value names a variant
OPTION_DEFAULTS = {"multiplier_order": "paper", "rank_by": "cost", "dual_solver": "batched"}
OPTION_LABELS = {"multiplier_order": "{} order", "rank_by": "{} ranking", "dual_solver": "{} solver"}
_FOLDER_RE = re.compile(r"^\d+_(?P<task>[^_]+)_(?P<algo>.+)_(?P<dyn>fitted|analytic)_s(?P<seed>-?\d+)$")


@dataclass
class Run:
    """One run: identity from its config, metrics as columns (each an array [n_rows])."""
    path: Path
    task: str
    algo: str
    drop_worst: int
    samples: int | None
    dynamics: str
    seed: int
    columns: dict[str, np.ndarray]
    n_rows: int
    bounds: str = "fixed"
    kl_tol: float = KL_TOL
    options: dict = field(default_factory=dict)  # algo.multiplier_order / rank_by / dual_solver

    @property
    def variant(self) -> str:
        return variant_name(self.algo, self.drop_worst, self.samples, self.bounds, self.kl_tol, self.options)


@dataclass
class Group:
    task: str
    variant: str
    dynamics: str
    runs: list[Run] = field(default_factory=list)
    truncated: list[dict] = field(default_factory=list)

    @property
    def key(self) -> str:
        return f"{self.task} | {self.variant} | {self.dynamics}"

    @property
    def n_iterations(self) -> int:
        return min(r.n_rows for r in self.runs)

    def curve(self, name: str, n: int | None = None) -> np.ndarray | None:
        """[n_seeds, n] of column `name` over the common prefix; None if a run lacks it."""
        n = self.n_iterations if n is None else n
        if not all(name in r.columns for r in self.runs):
            return None
        return np.stack([r.columns[name][:n] for r in self.runs])


def variant_name(algo: str, drop_worst: int, samples: int | None, bounds: str = "fixed",
                 kl_tol: float = KL_TOL, options: dict | None = None) -> str:
    """Display name; B-/D-/G-MDGPS with a bound scheme other than the authors' fixed bounds get it
    in parentheses (algo.dualist_bounds), and any variant solved to another KL tolerance than
    the default (algo.kl_tol) gets "tol <value>": "D-MDGPS (relative 0.95/1.05 tol 0.02 bounds)",
    "MDGPS (tol 0.02)". A variant with g or b whose `options` (multiplier_order, rank_by,
    dual_solver) differ from OPTION_DEFAULTS gets them in brackets: "D-MDGPS [authors order]"."""
    tol = "" if kl_tol == KL_TOL else f"tol {kl_tol:g}"
    if algo == "mdgps_drop_worst":
        name = f"MDGPS no {drop_worst}/{samples if samples is not None else '?'} worst"
        return f"{name} ({tol})" if tol else name
    name = VARIANT_NAMES.get(algo, algo)
    if algo in ("bmdgps", "dmdgps", "gmdgps") and (bounds != "fixed" or tol):
        name += f" ({' '.join(s for s in (bounds if bounds != 'fixed' else '', tol) if s)} bounds)"
    elif tol:
        name += f" ({tol})"
    extra = [OPTION_LABELS[k].format(v) for k, v in sorted((options or {}).items())
             if k in OPTION_DEFAULTS and v != OPTION_DEFAULTS[k]]
    if extra and algo in ("bmdgps", "dmdgps", "gmdgps"):
        name += f" [{', '.join(extra)}]"
    return name


# ---------------------------------------------------------------- reading


def _bound_scheme(algo: dict) -> str:
    """algo.dualist_bounds, with the factors for the relative and adaptive schemes (their
    variants differ only there): "relative 0.95/1.05" is chi_rel / xi_rel."""
    scheme = str(algo.get("dualist_bounds", "fixed"))
    if scheme in ("relative", "adaptive") and "chi_rel" in algo and "xi_rel" in algo:
        scheme += f" {float(algo['chi_rel']):g}/{float(algo['xi_rel']):g}"
    return scheme


def _identity(run_dir: Path) -> dict:
    """task/algo/drop_worst/dynamics/seed/samples from config_resolved.yaml, else the folder name."""
    cfg_path = run_dir / "config_resolved.yaml"
    if cfg_path.exists():
        cfg = yaml.safe_load(cfg_path.read_text()) or {}
        try:
            algo = cfg["algo"]
            return {"task": str(cfg["task"]["name"]), "algo": str(algo["name"]),
                    "drop_worst": int(algo.get("drop_worst", 0) or 0),
                    "dynamics": str(cfg["dynamics"]["kind"]), "seed": int(cfg["seed"]),
                    "samples": int(cfg["samples"]) if cfg.get("samples") is not None else None,
                    "bounds": _bound_scheme(algo), "kl_tol": float(algo.get("kl_tol", KL_TOL)),
                    "options": {k: str(algo[k]) for k in OPTION_DEFAULTS if k in algo}}
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{cfg_path}: missing or bad field ({exc!r}); expected task.name, "
                             "algo.name, algo.drop_worst, dynamics.kind, seed, samples") from exc
    m = _FOLDER_RE.match(run_dir.name)
    if m is None:
        raise ValueError(f"{run_dir}: no config_resolved.yaml and the folder name is not "
                         "<num>_<task>_<algo>_<dynamics>_s<seed>")
    algo = m["algo"]
    return {"task": m["task"], "algo": algo, "drop_worst": 1 if algo == "mdgps_drop_worst" else 0,
            "dynamics": m["dyn"], "seed": int(m["seed"]), "samples": None}


def load_runs(sweep: Path) -> tuple[list[Run], list[dict]]:
    """All runs under `sweep` (any depth) and the excluded ones ({"dir", "reason"})."""
    sweep = Path(sweep)
    if not sweep.is_dir():
        raise ValueError(f"sweep dir {sweep} does not exist or is not a directory")
    runs, excluded = [], []
    for mpath in sorted(sweep.rglob("metrics.csv")):
        run_dir = mpath.parent
        ident = _identity(run_dir)
        rows = read_metrics(mpath)
        if not rows:
            excluded.append({"dir": str(run_dir), "reason": "metrics.csv has no rows"})
            continue
        runs.append(Run(path=run_dir, columns=metrics_columns(rows), n_rows=len(rows), **ident))
    if not runs:
        raise ValueError(f"no runs in {sweep}: expected folders with metrics.csv "
                         "(and config_resolved.yaml), e.g. from `python -m dgps.train --multirun`")
    return runs, excluded


def group_runs(runs: list[Run], drop_incomplete: bool = False) -> list[Group]:
    groups: dict[tuple, Group] = {}
    for r in runs:
        k = (r.task, r.variant, r.dynamics)
        groups.setdefault(k, Group(*k)).runs.append(r)
    for g in groups.values():
        seeds = [r.seed for r in g.runs]
        dup = sorted({s for s in seeds if seeds.count(s) > 1})
        if dup:
            raise ValueError(f"group {g.key}: seed(s) {dup} appear in more than one run")
        g.runs.sort(key=lambda r: r.seed)
        longest = max(r.n_rows for r in g.runs)
        short = [r for r in g.runs if r.n_rows < longest]
        g.truncated = [{"seed": r.seed, "n_rows": r.n_rows, "dir": str(r.path),
                        "action": "dropped" if drop_incomplete else "group cut to common prefix"}
                       for r in short]
        if drop_incomplete:
            g.runs = [r for r in g.runs if r.n_rows == longest]
    return sorted(groups.values(), key=lambda g: (g.task, g.dynamics, g.variant))


# ---------------------------------------------------------------- statistics


def interval_entry(values) -> dict:
    """summary.json's statistics of a 1-D sample over seeds (None, NaN dropped): mean, the 95 %
    Student-t interval `ci95` and its `half_width`, the std (ddof 1), n; null where undefined."""
    iv = t_interval(values)
    ci = None if iv.half_width is None else [iv.lo, iv.hi]
    return {"mean": iv.mean, "ci95": ci, "half_width": iv.half_width, "std": iv.std, "n": iv.n}


def band(curves: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """[S, T] -> (mean [T], half width [T] or None for S = 1) of the Student-t interval."""
    mean = np.nanmean(curves, axis=0)
    s = curves.shape[0]
    if s < 2:
        return mean, None
    return mean, t_half_width(np.nanstd(curves, axis=0, ddof=1), s)


def _finite(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def run_scalars(run: Run, n: int) -> dict[str, float | int | None]:
    """Per-run scalars over its first n rows (None where the column is missing or not finite)."""
    c = run.columns

    def get(name):
        return c[name][:n] if name in c else None

    it = get("iteration")
    it = np.arange(n) if it is None else it

    def iters_within(dist, thr):  # the `iteration` value of the first row within thr (thr itself counts)
        return first_iteration_below(dist, thr, iterations=it, inclusive=True)

    out: dict[str, float | int | None] = {}
    safe, touch = get("safe_cost_total"), get("n_touch")
    out["cum_safe_cost"] = _finite(np.sum(safe)) if safe is not None else None
    # the paper's Fig. 3: MDGPS's safe cost peaks early (iteration 3); the height of that peak
    out["peak_safe_cost"] = _finite(np.max(safe)) if safe is not None else None
    out["peak_safe_cost_iteration"] = int(it[int(np.argmax(safe))]) if safe is not None else None
    out["n_touch_total"] = _finite(np.sum(touch)) if touch is not None else None
    # the paper's mechanism acts from iteration 3 on: the safe cost of those iterations
    late = it >= MECHANISM_ITERATION
    out["safe_cost_from_3"] = _finite(np.sum(safe[late])) if safe is not None and late.any() else None
    for split in ("train", "test"):
        d = get(f"final_dist_{split}")
        out[f"iters_to_0.1_{split}"] = iters_within(d, THRESHOLD_M) if d is not None else None
        out[f"final_dist_{split}"] = _finite(d[-1]) if d is not None else None
    # learning speed as a paired quantity: a run that never gets there counts as n iterations
    # (a lower bound: it would have needed at least one more), so that no seed drops out of the pair
    d = get("final_dist_train")
    hits = {"0.1": out["iters_to_0.1_train"],
            "0.05": iters_within(d, THRESHOLD_PRECISE_M) if d is not None else None}
    for thr, hit in hits.items():
        out[f"iters_to_{thr}_train_censored"] = None if d is None else (n if hit is None else hit)
    sec = get("seconds_iteration")
    out["seconds_per_iteration"] = _finite(np.mean(sec)) if sec is not None else None
    return out


METRICS = ("cum_safe_cost", "n_touch_total", "peak_safe_cost", "peak_safe_cost_iteration",
           "iters_to_0.1_train", "iters_to_0.1_test", "final_dist_train", "final_dist_test",
           "seconds_per_iteration", "safe_cost_from_3")
# per-iteration fractions of conditions (metrics.csv, dgps.algo.dualist_bounds.constraint_activity)
ACTIVITY = ("good_active_frac", "good_met_frac", "good_capped_frac", "bad_active_frac", "bad_met_frac",
            "bad_capped_frac")
PAIRED_METRICS = ("cum_safe_cost", "n_touch_total", "peak_safe_cost", "final_dist_train", "final_dist_test",
                  "iters_to_0.1_train_censored", "iters_to_0.05_train_censored", "safe_cost_from_3")
# the iteration-3 columns of algo.safety_metrics runs (dgps/algo/metrics.py safety_metrics)
MECHANISM_COLUMNS = ("b_least_safe_frac", "n_b_touch", "b_safe_share")


def summarize_group(g: Group) -> dict:
    n = g.n_iterations
    per_run = [run_scalars(r, n) for r in g.runs]
    metrics = {}
    for m in METRICS:
        vals = [p[m] for p in per_run]
        entry = interval_entry(vals)
        entry["values"] = vals
        if m.startswith("iters_to"):
            has_col = f"final_dist_{m.rsplit('_', 1)[1]}" in g.runs[0].columns
            entry["n_never_reached"] = sum(v is None for v in vals) if has_col else None
        metrics[m] = entry
    # fraction of all updates (conditions x iterations) in which each constraint was active, met,
    # capped: per run the mean over its iterations, then the Student-t interval over seeds
    activity = {}
    for name in ACTIVITY:
        curves = g.curve(name, n)
        if curves is not None:
            activity[name] = interval_entry(np.nanmean(curves, axis=1).tolist())
    return {"task": g.task, "variant": g.variant, "dynamics": g.dynamics,
            "seeds": [r.seed for r in g.runs], "n_seeds": len(g.runs), "n_iterations": n,
            "max_iterations": max(r.n_rows for r in g.runs), "truncated_runs": g.truncated,
            "metrics": metrics, "constraint_activity": activity}


def bootstrap_mean_ci(d: np.ndarray, n_boot: int = N_BOOTSTRAP, seed: int = BOOTSTRAP_SEED):
    """Percentile 95 % interval of the mean of d by resampling its entries with replacement."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, d.size, size=(n_boot, d.size))
    means = d[idx].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return [float(lo), float(hi)]


# the safety claims' equivalence test: a - b within +-15 % of b's mean (two one-sided t-tests)
EQUIVALENCE_MARGIN = 0.15
EQUIVALENCE_METRICS = ("cum_safe_cost", "safe_cost_from_3")


def paired(a: Group, b: Group) -> dict | None:
    """a - b over shared seeds (D-MDGPS - MDGPS, or analytic - fitted dynamics of one variant);
    None when no seed is shared."""
    from scipy import stats

    ra, rb = {r.seed: r for r in a.runs}, {r.seed: r for r in b.runs}
    seeds = sorted(set(ra) & set(rb))
    if not seeds:
        return None
    n = min(a.n_iterations, b.n_iterations)
    out = {"task": a.task, "dynamics": a.dynamics, "a": a.variant, "b": b.variant,
           "difference": "a - b", "seeds": seeds, "n_iterations": n}
    for m in PAIRED_METRICS:
        va = [run_scalars(ra[s], n)[m] for s in seeds]
        vb = [run_scalars(rb[s], n)[m] for s in seeds]
        if any(v is None for v in va + vb):
            out[m] = None
            continue
        xa, xb = np.asarray(va), np.asarray(vb)
        d = xa - xb
        p = None
        if d.size >= 2 and np.ptp(d) > 0:
            p = float(stats.ttest_rel(xa, xb).pvalue)
        out[m] = {"a": va, "b": vb, "differences": d.tolist(), "mean_difference": float(d.mean()),
                  "t_pvalue": p, "bootstrap_ci95": bootstrap_mean_ci(d) if d.size >= 2 else None,
                  "n_bootstrap": N_BOOTSTRAP, "bootstrap_seed": BOOTSTRAP_SEED}
        if m in EQUIVALENCE_METRICS and xb.mean() > 0:
            # "no safer and no less safe": within +-EQUIVALENCE_MARGIN of b's mean, with the power
            out[m]["equivalence"] = paired_equivalence(d, EQUIVALENCE_MARGIN * float(xb.mean()))
    return out


def _row_at(run: Run, name: str, iteration: int, n: int) -> float | None:
    """Column `name` of `run` at the row whose `iteration` is `iteration` (within its first n rows);
    None where the run lacks the column or the row, or the value is not finite."""
    if name not in run.columns:
        return None
    it = run.columns.get("iteration", np.arange(run.n_rows))[:n]
    rows = np.nonzero(it == iteration)[0]
    return _finite(run.columns[name][rows[0]]) if rows.size else None


def _paired_entry(va: list, vb: list | None = None) -> dict:
    """The statistics of `paired` for per-seed values va (and vb: then of va - vb)."""
    from scipy import stats

    xa = np.asarray(va, dtype=float)
    d = xa if vb is None else xa - np.asarray(vb, dtype=float)
    p = None
    if d.size >= 2 and np.ptp(d) > 0:
        p = float(stats.ttest_1samp(d, 0.0).pvalue)
    return {"differences": d.tolist(), "mean_difference": float(d.mean()), "n_negative": int((d < 0).sum()),
            "t_pvalue": p, "bootstrap_ci95": bootstrap_mean_ci(d) if d.size >= 2 else None,
            "n_bootstrap": N_BOOTSTRAP, "bootstrap_seed": BOOTSTRAP_SEED}


def mechanism(a: Group, b: Group, k: int = MECHANISM_ITERATION) -> dict | None:
    """The paper's iteration-k mechanism of variant a against MDGPS b over their shared seeds:
    "b_at_k", per seed the MECHANISM_COLUMNS of a at iteration k (is its b sample the least
    safe, did it touch the obstacle, its safe-cost share; None without algo.safety_metrics), with
    their mean over seeds; "next_safe_cost_change": per seed (safe[k + 1] - safe[k]) of a minus
    that of b, its mean, the seeds where it is negative (a's safe cost fell relative to MDGPS's),
    the one-sample t-test of the mean against 0 (the paired t-test) and the bootstrap interval.
    None when no seed is shared or the runs end before iteration k + 1."""
    ra, rb = {r.seed: r for r in a.runs}, {r.seed: r for r in b.runs}
    seeds = sorted(set(ra) & set(rb))
    n = min(a.n_iterations, b.n_iterations)
    if not seeds:
        return None
    change = {}
    for side, runs in (("a", ra), ("b", rb)):
        vals = [(_row_at(runs[s], "safe_cost_total", k + 1, n), _row_at(runs[s], "safe_cost_total", k, n))
                for s in seeds]
        if any(v is None for pair in vals for v in pair):
            return None
        change[side] = [x - y for x, y in vals]
    out = {"task": a.task, "dynamics": a.dynamics, "a": a.variant, "b": b.variant, "seeds": seeds,
           "iteration": k, "b_at_k": {}}
    for col in MECHANISM_COLUMNS:
        vals = [_row_at(ra[s], col, k, n) for s in seeds]
        out["b_at_k"][col] = None if any(v is None for v in vals) else {"values": vals, "mean": float(np.mean(vals))}
    out["next_safe_cost_change"] = dict(_paired_entry(change["a"], change["b"]), a=change["a"], b=change["b"])
    return out


# ---------------------------------------------------------------- figures


def _plot_band(ax, g: Group, col: str, label: str, style: str = "-"):
    y = g.curve(col)
    if y is None:
        return False
    it = g.curve("iteration")
    x = it[0] if it is not None else np.arange(y.shape[1])
    mean, hw = band(y)
    (line,) = ax.plot(x, mean, style, label=f"{label} (n={y.shape[0]})")
    if hw is not None:
        ax.fill_between(x, mean - hw, mean + hw, color=line.get_color(), alpha=0.2, lw=0)
        for seed_curve in y:  # the seeds themselves, thin, as in the paper's per-run curves
            ax.plot(x, seed_curve, style, color=line.get_color(), lw=0.5, alpha=0.35)
    return True


def _save(fig, path: Path) -> Path:
    from matplotlib.ticker import MaxNLocator

    for a in fig.axes:
        a.set_xlabel("iteration")
        a.xaxis.set_major_locator(MaxNLocator(integer=True))
        a.grid(alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


# the paired-differences figure: (metric, axis title, scaled to MDGPS's mean in %)
PAIRED_PANELS = (("cum_safe_cost", "cumulative safe cost, A - B [% of B's mean]", True),
                 ("n_touch_total", "touching samples, A - B", False),
                 ("iters_to_0.1_train_censored", "iterations to 0.1 m (train), A - B", False))


def _save_paired(pairs: list, base: str, tag: str, path: Path) -> Path:
    """One row per variant A: its per-seed differences from the baseline variant `base` (dots),
    their mean with the bootstrap 95 % interval (bar), and for the safe cost the equivalence
    margin (shaded)."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(PAIRED_PANELS), figsize=(13, 0.55 * len(pairs) + 1.9), sharey=True)
    rng = np.random.default_rng(0)  # the dots' vertical jitter only
    for ax, (metric, title, relative) in zip(axes, PAIRED_PANELS):
        for row, (v, p) in enumerate(pairs):
            e = p.get(metric)
            if not e:
                continue
            scale = 1.0
            if relative:
                scale = 100.0 / max(float(np.mean(e["b"])), 1e-12)
            d = np.asarray(e["differences"]) * scale
            ax.plot(d, row + rng.uniform(-0.18, 0.18, d.size), "o", ms=3, alpha=0.45, color="C0")
            lo, hi = (e["bootstrap_ci95"] or [np.nan, np.nan])
            pval = e["t_pvalue"]
            ax.errorbar(e["mean_difference"] * scale, row, xerr=[[(e["mean_difference"] - lo) * scale],
                        [(hi - e["mean_difference"]) * scale]], fmt="D", color="k" if (pval or 1) >= 0.05 else "C3",
                        ms=5, capsize=3)
            ax.annotate(f"n={d.size}" + ("" if pval is None else f", p={pval:.2g}"), (1.0, row),
                        xycoords=("axes fraction", "data"), xytext=(-3, 6), textcoords="offset points",
                        ha="right", fontsize=7)
        if relative:
            ax.axvspan(-100 * EQUIVALENCE_MARGIN, 100 * EQUIVALENCE_MARGIN, color="C2", alpha=0.12, lw=0)
        ax.axvline(0, color="k", lw=0.7)
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].set_yticks(range(len(pairs)), [v for v, _ in pairs], fontsize=8)
    axes[0].invert_yaxis()
    fig.suptitle(f"A paired with B = {base} over their seeds ({tag})\ndots: seeds, diamond: mean with "
                 f"bootstrap 95 % (red: paired t p < 0.05), green: ±{EQUIVALENCE_MARGIN:.0%} of B's mean", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _fig_name(task: str, kind: str, dynamics: str) -> str:
    prefix = FIG_NUMBERS.get(task, {}).get(kind, SUFFIX_NAMES[kind])
    if prefix != SUFFIX_NAMES[kind]:
        prefix = f"{prefix}_{SUFFIX_NAMES[kind]}"
    suffix = "" if dynamics == "fitted" else f"_{dynamics}"
    return f"{prefix}_{task}{suffix}.png"


def make_figures(groups: list[Group], out: Path, baseline: str = "MDGPS") -> tuple[list[str], list[str]]:
    """Writes the figures the sweep has data for; returns (written names, skipped reasons)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written, skipped = [], []
    by_td: dict[tuple[str, str], dict[str, Group]] = {}
    for g in groups:
        by_td.setdefault((g.task, g.dynamics), {})[g.variant] = g
    for (task, dyn), vs in sorted(by_td.items()):
        tag = f"{task}, {dyn} dynamics"
        drops = sorted(v for v in vs if v.startswith("MDGPS no "))
        if "MDGPS" in vs and drops:
            fig, ax = plt.subplots(2, 1, figsize=(6.4, 6), sharex=True)
            for v in ["MDGPS", *drops]:
                _plot_band(ax[0], vs[v], "final_dist_train", v)
                _plot_band(ax[1], vs[v], "safe_cost_total", v)
            ax[0].set_ylabel("final distance, train [m]")
            ax[1].set_ylabel("total safe-distance cost")
            ax[0].set_title(f"MDGPS vs dropping the worst samples ({tag})")
            written.append(_save(fig, out / _fig_name(task, "drop", dyn)).name)
        else:
            skipped.append(f"{_fig_name(task, 'drop', dyn)}: needs MDGPS and an 'MDGPS no k/N worst' group")
        # MDGPS, B-MDGPS, D-MDGPS, then the same variants with other bound schemes or options, and G-MDGPS
        main = [v for v in MAIN_VARIANTS if v in vs] + sorted(
            v for v in vs if v.startswith(("B-MDGPS ", "D-MDGPS ", "G-MDGPS")))
        active = [v for v in main if any(vs[v].curve(c) is not None for c in ACTIVITY)]
        if active:
            fig, ax = plt.subplots(1, 2, figsize=(12, 3.8), sharey=True)
            for v in active:
                for col, a, style in (("good_met_frac", 0, "-"), ("good_capped_frac", 0, ":"),
                                      ("bad_active_frac", 1, "-"), ("bad_met_frac", 1, ":")):
                    if vs[v].curve(col) is not None:
                        _plot_band(ax[a], vs[v], col, f"{v}: {col.replace('_frac', '').replace('_', ' ')}", style)
            ax[0].set_title("good constraint: met (solid), capped (dotted)")
            ax[1].set_title("bad constraint: active (solid), met (dotted)")
            ax[0].set_ylabel("fraction of conditions")
            fig.suptitle(f"Dualist constraint activity ({tag})")
            written.append(_save(fig, out / f"constraint_activity_{task}{'' if dyn == 'fitted' else '_' + dyn}.png").name)
        if main:
            fig, ax = plt.subplots(figsize=(6.4, 3.6))
            for v in main:
                _plot_band(ax, vs[v], "safe_cost_total", v)
            ax.set_ylabel("total safe-distance cost")
            ax.set_title(f"Safe-distance cost of the samples ({tag})")
            written.append(_save(fig, out / _fig_name(task, "safe", dyn)).name)
            fig, ax = plt.subplots(2, 1, figsize=(6.4, 6), sharex=True)
            for v in main:
                _plot_band(ax[0], vs[v], "final_dist_train", v)
                _plot_band(ax[1], vs[v], "final_dist_test", v)
            ax[0].set_ylabel("final distance, train [m]")
            ax[1].set_ylabel("final distance, test [m]")
            for a in ax:
                a.axhline(THRESHOLD_M, color="k", lw=0.7, ls=":")
            ax[0].set_title(f"Global policy: final distance to target ({tag})")
            written.append(_save(fig, out / _fig_name(task, "dist", dyn)).name)
        else:
            for kind in ("safe", "dist"):
                skipped.append(f"{_fig_name(task, kind, dyn)}: no MDGPS/B-MDGPS/D-MDGPS group")
        pairs = [(v, paired(vs[v], vs[baseline])) for v in main if v != baseline and baseline in vs]
        pairs = [(v, p) for v, p in pairs if p is not None]
        if pairs:
            written.append(_save_paired(pairs, baseline, tag, out / f"paired_{task}{'' if dyn == 'fitted' else '_' + dyn}.png").name)
    tasks = sorted({g.task for g in groups})
    for task in tasks:
        fit = {g.variant: g for g in groups if g.task == task and g.dynamics == "fitted"}
        ana = {g.variant: g for g in groups if g.task == task and g.dynamics == "analytic"}
        both = [v for v in sorted(fit) if v in ana]
        name = f"fitted_vs_analytic_{task}.png"
        if not both:
            skipped.append(f"{name}: no variant with both fitted and analytic dynamics")
            continue
        fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
        for v in both:
            for kind, style in (("fitted", "-"), ("analytic", "--")):
                g = fit[v] if kind == "fitted" else ana[v]
                _plot_band(ax[0], g, "safe_cost_total", f"{v} {kind}", style)
                _plot_band(ax[1], g, "final_dist_train", f"{v} {kind}", style)
                _plot_band(ax[2], g, "seconds_iteration", f"{v} {kind}", style)
        ax[0].set_title("total safe-distance cost")
        ax[1].set_title("final distance, train [m]")
        ax[2].set_title("seconds per iteration")
        fig.suptitle(f"Fitted vs analytic dynamics ({task})")
        written.append(_save(fig, out / name).name)
    return written, skipped


# ---------------------------------------------------------------- table


def _fmt(entry: dict | None, digits: int = 3) -> str:
    if entry is None or entry.get("mean") is None:
        never = (entry or {}).get("n_never_reached")
        return f"never ({never} runs)" if never else "n/a"
    m, hw = entry["mean"], entry.get("half_width")
    s = f"{m:.{digits}g}" if hw is None else f"{m:.{digits}g} ± {hw:.2g}"
    if entry.get("n_never_reached"):
        s += f" ({entry['n_never_reached']} never)"
    return s


def markdown_table(summary: dict) -> str:
    head = ("| task | dynamics | variant | seeds | iters | cum. safe cost | touching samples "
            "| iters to 0.1 m train | iters to 0.1 m test | final dist train [m] "
            "| final dist test [m] | s / iter |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for g in summary["groups"].values():
        m = g["metrics"]
        lines.append(f"| {g['task']} | {g['dynamics']} | {g['variant']} | {g['n_seeds']} "
                     f"| {g['n_iterations']} | {_fmt(m['cum_safe_cost'])} | {_fmt(m['n_touch_total'])} "
                     f"| {_fmt(m['iters_to_0.1_train'])} | {_fmt(m['iters_to_0.1_test'])} "
                     f"| {_fmt(m['final_dist_train'])} | {_fmt(m['final_dist_test'])} "
                     f"| {_fmt(m['seconds_per_iteration'])} |")
    lines.append("")
    lines.append("Mean ± 95 % Student-t half width over seeds; 'never': runs that never got within "
                 "0.1 m (left out of that mean).")
    act = [g for g in summary["groups"].values() if g.get("constraint_activity")]
    if act:
        cols = [c for c in ACTIVITY if any(c in g["constraint_activity"] for g in act)]
        lines += ["", "| task | dynamics | variant | " + " | ".join(c.replace("_frac", "").replace("_", " ")
                                                                   for c in cols) + " |",
                  "|" + "---|" * (3 + len(cols))]
        for g in act:
            cells = [_fmt(g["constraint_activity"].get(c), 2) for c in cols]
            lines.append(f"| {g['task']} | {g['dynamics']} | {g['variant']} | " + " | ".join(cells) + " |")
        lines.append("")
        lines.append("Fraction of updates (conditions x iterations) in which each dualist constraint was "
                     "active (multiplier > 0), met (bound holds to the solver's tolerance algo.kl_tol: "
                     "10 % unless the variant names another 'tol') or capped (multiplier at its cap, "
                     "bound violated); mean ± 95 % interval over seeds.")
    if summary["paired"]:
        lines += ["", "| task | dynamics | a - b | seeds | metric | mean difference | "
                  "bootstrap 95 % | paired t p |", "|---|---|---|---|---|---|---|---|"]
        for p in summary["paired"]:
            for m in PAIRED_METRICS:
                e = p.get(m)
                if e is None:
                    continue
                ci = "n/a" if e["bootstrap_ci95"] is None else \
                    f"[{e['bootstrap_ci95'][0]:.3g}, {e['bootstrap_ci95'][1]:.3g}]"
                pv = "n/a" if e["t_pvalue"] is None else f"{e['t_pvalue']:.3g}"
                lines.append(f"| {p['task']} | {p['dynamics']} | {p['a']} - {p['b']} "
                             f"| {len(p['seeds'])} | {m} | {e['mean_difference']:.3g} | {ci} | {pv} |")
    lines += _equivalence_table(summary["paired"])
    lines += _mechanism_table(summary.get("mechanism", []), summary["groups"])
    return "\n".join(lines) + "\n"


def _equivalence_table(paired_entries: list[dict]) -> list[str]:
    """The safety metrics' equivalence tests (`paired_equivalence`: a - b within +-15 % of b's
    mean), one row per pair and metric that has one."""
    rows = [(p, m, p[m]["equivalence"]) for p in paired_entries for m in EQUIVALENCE_METRICS
            if p.get(m) and p[m].get("equivalence")]
    if not rows:
        return []
    out = ["", f"| task | a - b | seeds | metric | margin (±{EQUIVALENCE_MARGIN:.0%} of b) | mean difference "
           "| TOST p | equivalent | power at 0 | detectable (80 %) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for p, m, e in rows:
        out.append(f"| {p['task']} | {p['a']} - {p['b']} | {e['n']} | {m} | {e['margin']:.3g} "
                   f"| {e['mean_difference']:.3g} | {e['p']:.3g} | {'yes' if e['equivalent'] else 'no'} "
                   f"| {e['power']:.2f} | {e['detectable']:.3g} |")
    out += ["", "Equivalence: two one-sided paired t-tests at 5 % that a - b lies within the margin; "
            "power: the chance of showing equivalence if the true difference were 0, at the observed "
            "spread; detectable: the true difference a two-sided paired t-test finds 80 % of the time."]
    return out


def _mechanism_table(mech: list[dict], groups: dict) -> list[str]:
    """summary.md's iteration-3 lines: the safe cost from iteration 3 on per group, and the
    mechanism of every variant against MDGPS (empty where no run reaches iteration 4)."""
    if not mech:
        return []
    k = mech[0]["iteration"]
    lines = ["", f"| task | dynamics | variant | safe cost, iterations >= {k} |", "|---|---|---|---|"]
    for g in groups.values():
        lines.append(f"| {g['task']} | {g['dynamics']} | {g['variant']} | {_fmt(g['metrics'].get('safe_cost_from_3'))} |")
    lines += ["", f"| task | dynamics | a vs b | seeds | b least safe at {k} | b touched at {k} "
              f"| b safe share at {k} | next safe cost change, a - b | seeds a - b < 0 | bootstrap 95 % | t p |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for e in mech:
        cell = lambda c: "n/a" if e["b_at_k"].get(c) is None else f"{e['b_at_k'][c]['mean']:.3g}"  # noqa: E731
        ch = e["next_safe_cost_change"]
        ci = "n/a" if ch["bootstrap_ci95"] is None else f"[{ch['bootstrap_ci95'][0]:.3g}, {ch['bootstrap_ci95'][1]:.3g}]"
        pv = "n/a" if ch["t_pvalue"] is None else f"{ch['t_pvalue']:.3g}"
        lines.append(f"| {e['task']} | {e['dynamics']} | {e['a']} vs {e['b']} | {len(e['seeds'])} "
                     f"| {cell('b_least_safe_frac')} | {cell('n_b_touch')} | {cell('b_safe_share')} "
                     f"| {ch['mean_difference']:.3g} | {ch['n_negative']} | {ci} | {pv} |")
    lines += ["", f"Iteration {k} (0-based): b least safe / touched: the mean over seeds of b_least_safe_frac / "
              "n_b_touch (algo.safety_metrics); next safe cost change: per seed (safe[k+1] - safe[k]) of a minus "
              "that of b, negative where a's safe cost fell relative to MDGPS."]
    return lines


# ---------------------------------------------------------------- entry point


def summarize(sweep: Path, out: Path | None = None, drop_incomplete: bool = False,
              figures: bool = True, baseline: str | None = None) -> dict:
    """Reads the sweep, writes figures, summary.json and summary.md into `out`; returns the summary.
    baseline: the variant every other is paired against (default MDGPS, at the same tolerance)."""
    sweep = Path(sweep)
    runs, excluded = load_runs(sweep)
    groups = group_runs(runs, drop_incomplete)
    out = sweep / "figures" if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = {
        "sweep": str(sweep), "n_runs": len(runs), "excluded_runs": excluded,
        "conventions": {
            "interval": "Student-t 95 % over seeds (ddof 1); null for one seed",
            "incomplete_runs": "dropped" if drop_incomplete else "group cut to its shortest run",
            "iters_to_0.1": "first 0-based iteration with final distance <= 0.1 m; "
                            "never-reached runs counted in n_never_reached, excluded from the mean",
            "iters_to_*_train_censored": "paired only: first 0-based iteration with the training "
                                         "distance <= 0.1 m (0.05 m), a never-reached run counted as "
                                         "the number of iterations compared (a lower bound)",
            "paired": "a - b over shared seeds, both cut to the shorter group; scipy ttest_rel; "
                      f"percentile bootstrap of the mean, {N_BOOTSTRAP} resamples, seed {BOOTSTRAP_SEED}",
            "safe_cost_from_3": f"sum of safe_cost_total over the rows with iteration >= {MECHANISM_ITERATION}",
            "mechanism": f"variant vs MDGPS at iteration {MECHANISM_ITERATION}: its b columns there, and per "
                         "seed (safe[k+1] - safe[k]) of the variant minus MDGPS's; one-sample t-test against 0"},
        "groups": {g.key: summarize_group(g) for g in groups},
        "paired": [],
        "mechanism": [],
    }
    idx = {(g.task, g.variant, g.dynamics): g for g in groups}
    for (task, variant, dyn), g in idx.items():  # every variant against MDGPS on the same seeds,
        # solved to the same KL tolerance where that MDGPS was run
        same_tol = variant_name("mdgps", 0, None, "fixed", g.runs[0].kl_tol)
        base = baseline or (same_tol if (task, same_tol, dyn) in idx else "MDGPS")
        if variant != base and (task, base, dyn) in idx:
            p = paired(g, idx[(task, base, dyn)])
            if p is not None:
                summary["paired"].append(p)
            mech = mechanism(g, idx[(task, base, dyn)])
            if mech is not None:
                summary["mechanism"].append(mech)
    for (task, variant, dyn), g in idx.items():  # the same variant on both dynamics models
        if dyn == "analytic" and (task, variant, "fitted") in idx:
            p = paired(g, idx[(task, variant, "fitted")])
            if p is not None:
                p.update(dynamics="analytic - fitted", a=f"{variant} analytic", b=f"{variant} fitted")
                summary["paired"].append(p)
    if baseline is not None and not any(v == baseline for _, v, _ in idx):
        raise ValueError(f"--baseline: no variant {baseline!r} in the sweep; its variants: "
                         f"{sorted({v for _, v, _ in idx})}")
    written, skipped = make_figures(groups, out, baseline or "MDGPS") if figures else ([], ["figures disabled"])
    summary["figures"], summary["figures_skipped"] = written, skipped
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False))
    (out / "summary.md").write_text(markdown_table(summary))
    return summary


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dgps.tools.sweep_report", description=__doc__.splitlines()[0])
    ap.add_argument("sweep", type=Path, help="Hydra multirun directory")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default <sweep>/figures)")
    ap.add_argument("--drop-incomplete", action="store_true",
                    help="drop runs shorter than the longest of their group instead of cutting the group")
    ap.add_argument("--no-figures", action="store_true", help="only summary.json / summary.md")
    ap.add_argument("--baseline", default=None, metavar="VARIANT",
                    help="pair every variant against this one instead of MDGPS (a variant name as the "
                         "summary table prints it)")
    a = ap.parse_args(argv)
    try:
        s = summarize(a.sweep, a.out, a.drop_incomplete, figures=not a.no_figures, baseline=a.baseline)
    except ValueError as exc:
        print(f"dgps.tools.sweep_report: error: {exc}", file=sys.stderr)
        return 2
    print(markdown_table(s))
    for g in s["groups"].values():
        for t in g["truncated_runs"]:
            print(f"note: {g['task']} | {g['variant']} | {g['dynamics']}: seed {t['seed']} has "
                  f"{t['n_rows']} rows ({t['action']})", file=sys.stderr)
    for e in s["excluded_runs"]:
        print(f"note: excluded {e['dir']}: {e['reason']}", file=sys.stderr)
    for sk in s["figures_skipped"]:
        print(f"skipped {sk}", file=sys.stderr)
    out = a.out or a.sweep / "figures"
    print(f"wrote {len(s['figures'])} figures, summary.json, summary.md to {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
