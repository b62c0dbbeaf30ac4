"""Per-run figures from metrics.csv (matplotlib, Agg): what a researcher looks at first.

`plot_run(run_dir)` writes figures/learning.png and figures/constraints.png; `run_figures(rows,
title)` builds the same figures without writing them (for tests and notebooks).

- learning: the global policy's final distance to the targets (and the samples'), the mean sample
  cost, the samples' safe-distance cost and the supervised loss, per iteration;
- constraints, per condition: KL(p || pbar) / eps (log axis, the bound at 1), the KL bound eps,
  the KL divergences to the good and bad samples, the dualist multipliers omega and nu, the step
  multiplier, and, when metrics.csv has them (`good_active_frac`, ...), the fraction of conditions
  whose good / bad constraint is active, met or capped.
A y axis is logarithmic where its values are positive and span more than `LOG_SPAN` (a ratio: a
spike then does not flatten the rest), linear otherwise; no symlog. Non-positive KL values (and
ratios) are left out of their panels.
"""
from __future__ import annotations

import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.ticker import LogFormatter, MaxNLocator  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from dgps.run.run_io import RESOLVED_CONFIG_NAME, metrics_columns, read_metrics  # noqa: E402

LOG_SPAN = 20.0  # max / min above which a positive axis goes logarithmic
LEGEND_SIZE = 9
DPI = 110

# (column, label): the dualist constraint panel, drawn when any of these columns exists
DUALIST_FRACTIONS = (
    ("good_active_frac", "good: active"),
    ("good_met_frac", "good: met"),
    ("good_capped_frac", "good: capped"),
    ("bad_active_frac", "bad: active"),
    ("bad_met_frac", "bad: met"),
)
_FRACTION_STYLE = {"good_active_frac": ("tab:green", "-"), "good_met_frac": ("tab:green", "--"),
                   "good_capped_frac": ("tab:olive", ":"), "bad_active_frac": ("tab:red", "-"),
                   "bad_met_frac": ("tab:red", "--")}


class _Table:
    """metrics rows as columns (`dgps.run.run_io.metrics_columns`); a missing column, an empty or a
    non-numeric cell reads as NaN."""

    def __init__(self, rows: list[dict]):
        self.n = len(rows)
        self.columns = metrics_columns(rows)
        self.it = self.col("iteration")

    def has(self, name: str) -> bool:
        return name in self.columns

    def col(self, name: str) -> np.ndarray:
        """Column `name` [n rows], a copy (NaN throughout where no row has it)."""
        c = self.columns.get(name)
        return np.full(self.n, np.nan) if c is None else c.copy()

    def conditions(self) -> list[int]:
        found = {int(m[1]) for k in self.columns for m in [re.match(r"^kl_prior_c(\d+)$", k)] if m}
        return sorted(found)


class _PlainLogFormatter(LogFormatter):
    """Minor log ticks as plain numbers (2, 30, 0.05), not 2 x 10^1."""

    def _num_to_string(self, x, vmin, vmax):
        return f"{x:g}"


def _scale(ax, values: list[np.ndarray]) -> str:
    """Log y axis where the (finite) values are all positive and span more than LOG_SPAN; linear
    otherwise. On a log axis the decades are labelled, and when it spans at most two decades a
    subset of the minor ticks too. Returns the scale."""
    v = np.concatenate([np.ravel(x) for x in values]) if values else np.array([])
    v = v[np.isfinite(v)]
    log = len(v) > 0 and bool((v > 0).all()) and v.max() / v.min() > LOG_SPAN
    if log:
        ax.set_yscale("log")
        ax.yaxis.set_minor_formatter(_PlainLogFormatter(labelOnlyBase=False, minor_thresholds=(2, 0.5)))
    else:
        ax.set_yscale("linear")
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 4), useMathText=True)
    return "log" if log else "linear"


def _positive(y: np.ndarray) -> np.ndarray:
    return np.where(y > 0, y, np.nan)


def _finish(ax, ylabel: str, title: str, legend: bool = True) -> None:
    ax.set_title(title)
    ax.set_xlabel("iteration")
    ax.set_ylabel(ylabel)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.grid(alpha=0.3, which="major")
    ax.grid(alpha=0.12, which="minor")
    if legend and ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=LEGEND_SIZE)


def _no_data(ax, what: str) -> None:
    ax.text(0.5, 0.5, f"no {what} in metrics.csv", ha="center", va="center", transform=ax.transAxes,
            color="0.4")


def _cond_colors(conds: list[int]) -> dict[int, tuple]:
    cmap = plt.get_cmap("tab10" if len(conds) <= 10 else "tab20")
    return {c: cmap(k % cmap.N) for k, c in enumerate(conds)}


def _learning(t: _Table, title: str):
    fig, axes = plt.subplots(2, 2, figsize=(12, 8))
    it = t.it
    # distance to the targets
    ax = axes[0, 0]
    lines = [("final_dist_train", "policy, train conditions", "o-", "tab:blue"),
             ("final_dist_test", "policy, test conditions", "s--", "tab:purple"),
             ("sample_dist_train", "samples, train conditions", "^:", "tab:gray")]
    ys = [(t.col(k), lab, st, c) for k, lab, st, c in lines if t.has(k)]
    if ys:
        _scale(ax, [y for y, *_ in ys])
        for y, lab, st, c in ys:
            ax.plot(it, y, st, color=c, label=lab)
    else:
        _no_data(ax, "final distance")
    _finish(ax, "final distance to target [m]", "Distance to the target at the last step")
    # the rest: one column each
    for ax, key, ylabel, ttl, color in (
        (axes[0, 1], "mean_sample_cost", "cost (task units)", "Mean cost of the samples", "tab:gray"),
        (axes[1, 0], "safe_cost_total", "cost (task units)", "Safe-distance cost of the samples (total)", "tab:red"),
        (axes[1, 1], "supervised_loss", "loss", "Supervised loss of the global policy", "tab:green"),
    ):
        if t.has(key) and np.isfinite(t.col(key)).any():
            y = t.col(key)
            _scale(ax, [y])
            ax.plot(it, y, "o-", color=color)
        else:
            _no_data(ax, key)
        _finish(ax, ylabel, ttl, legend=False)
    fig.suptitle(f"{title}: learning" if title else "learning", fontsize=14)
    fig.tight_layout()
    return fig


def _per_condition(ax, t: _Table, conds, colors, keys_styles, positive=False):
    """One line per (condition, key); returns whether anything was drawn."""
    ys = []
    for key, style in keys_styles:
        for c in conds:
            if t.has(f"{key}_c{c}"):
                y = t.col(f"{key}_c{c}")
                ys.append((y if not positive else _positive(y), c, style))
    if not ys or not any(np.isfinite(y).any() for y, *_ in ys):
        return False
    _scale(ax, [y for y, *_ in ys])
    for y, c, style in ys:
        ax.plot(t.it, y, style, color=colors[c], marker="o", ms=3)
    return True


def _constraints(t: _Table, title: str):
    conds = t.conditions()
    colors = _cond_colors(conds)
    dualist = [(k, lab) for k, lab in DUALIST_FRACTIONS if t.has(k)]
    fig, axes = plt.subplots(2, 3, figsize=(16, 8.5))
    ax = axes.ravel()
    it = t.it

    # KL(p || pbar) / eps: a ratio, on a log axis when a spike would flatten the rest
    ys = [_positive(t.col(f"kl_prior_c{c}") / t.col(f"eps_c{c}")) for c in conds if t.has(f"eps_c{c}")]
    if ys and any(np.isfinite(y).any() for y in ys):
        _scale(ax[0], ys + [np.ones(1)])
        for c, y in zip([c for c in conds if t.has(f"eps_c{c}")], ys):
            ax[0].plot(it, y, "-", marker="o", ms=3, color=colors[c])
        ax[0].axhline(1.0, color="k", lw=1.0, ls="--")
        ax[0].legend([Line2D([], [], color="k", ls="--")], ["bound: KL = eps"], fontsize=LEGEND_SIZE)
    else:
        _no_data(ax[0], "kl_prior / eps")
    _finish(ax[0], "KL(p || p_bar) / eps", "KL to the previous controller, over its bound", legend=False)

    if not _per_condition(ax[1], t, conds, colors, [("eps", "-")], positive=True):
        _no_data(ax[1], "eps")
    _finish(ax[1], "eps [nats]", "KL bound eps (step size)", legend=False)

    if _per_condition(ax[2], t, conds, colors, [("kl_good", "-"), ("kl_bad", "--")], positive=True):
        ax[2].legend([Line2D([], [], color="k", ls="-"), Line2D([], [], color="k", ls="--")],
                     ["KL(p || good samples)", "KL(p || bad samples)"], fontsize=LEGEND_SIZE)
    else:
        _no_data(ax[2], "kl_good / kl_bad")
    _finish(ax[2], "KL [nats]", "KL to the good and bad sample fits", legend=False)

    if _per_condition(ax[3], t, conds, colors, [("omega", "-"), ("nu", "--")]):
        ax[3].legend([Line2D([], [], color="k", ls="-"), Line2D([], [], color="k", ls="--")],
                     ["omega (good)", "nu (bad)"], fontsize=LEGEND_SIZE)
    else:
        _no_data(ax[3], "omega / nu")
    _finish(ax[3], "multiplier (cost per nat)", "Dualist multipliers", legend=False)

    if not _per_condition(ax[4], t, conds, colors, [("step_mult", "-")]):
        _no_data(ax[4], "step_mult")
    _finish(ax[4], "step multiplier (x base step)", "Step-size multiplier", legend=False)

    if dualist:
        a = ax[5]
        for k, lab in dualist:
            color, ls = _FRACTION_STYLE[k]
            a.plot(it, t.col(k), ls, marker="o", ms=3, color=color, label=lab)
        a.set_ylim(-0.05, 1.05)
        _finish(a, "fraction of conditions", "Dualist constraints: active / met / capped")
    else:
        ax[5].set_visible(False)

    if conds:
        handles = [Line2D([], [], color=colors[c], lw=2) for c in conds]
        fig.legend(handles, [f"condition {c}" for c in conds], loc="lower center", fontsize=LEGEND_SIZE,
                   ncol=min(len(conds), 10), frameon=False)
    fig.suptitle(f"{title}: trust region and dualist constraints" if title else
                 "trust region and dualist constraints", fontsize=14)
    fig.tight_layout(rect=(0, 0.05 if conds else 0, 1, 1))
    return fig


def run_figures(rows: list[dict], title: str = "") -> dict[str, plt.Figure]:
    """The figures of one run's metrics rows (read_metrics), by file stem; the caller closes them."""
    t = _Table(rows)
    return {"learning": _learning(t, title), "constraints": _constraints(t, title)}


def run_title(run_dir: Path) -> str:
    """"<task> <algo> seed <seed>" from the run's config_resolved.yaml, else the directory name."""
    run_dir = Path(run_dir)
    try:
        c = OmegaConf.load(run_dir / RESOLVED_CONFIG_NAME)
        return f"{c.task.name} {c.algo.name} seed {c.seed}"
    except Exception:  # no config or another layout: the directory names the run
        return run_dir.name


def plot_run(run_dir: Path, title: str = "") -> list[Path]:
    """Writes figures/{learning,constraints}.png; returns their paths. The figure titles name the
    run: `title` (the loop passes task, algo, dynamics and seed), else from its config."""
    run_dir = Path(run_dir)
    rows = read_metrics(run_dir / "metrics.csv")
    if not rows:
        return []
    out = run_dir / "figures"
    out.mkdir(exist_ok=True)
    title = title or run_title(run_dir)
    paths = []
    for name, fig in run_figures(rows, f"{title} ({run_dir.name})").items():
        p = out / f"{name}.png"
        fig.savefig(p, dpi=DPI)
        plt.close(fig)
        paths.append(p)
    return paths
