"""Per-run figures from metrics.csv (matplotlib, Agg): what a researcher looks at first."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from dgps.run_io import read_metrics  # noqa: E402


def plot_run(run_dir: Path, title: str = "") -> list[Path]:
    """Writes figures/{learning,constraints}.png; returns their paths."""
    run_dir = Path(run_dir)
    rows = read_metrics(run_dir / "metrics.csv")
    if not rows:
        return []
    out = run_dir / "figures"
    out.mkdir(exist_ok=True)
    it = np.array([r["iteration"] for r in rows])

    def col(name):
        return np.array([r.get(name, np.nan) for r in rows], dtype=float)

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    ax[0].plot(it, col("safe_cost_total"), "o-", color="tab:red")
    ax[0].set_title("total safe-distance cost of the samples")
    ax[1].plot(it, col("final_dist_train"), "o-", label="train")
    if "final_dist_test" in rows[0]:
        ax[1].plot(it, col("final_dist_test"), "s--", label="test")
    ax[1].set_title("global policy: final distance to target [m]")
    ax[1].legend()
    ax[2].plot(it, col("mean_sample_cost"), "o-", color="tab:gray")
    ax[2].set_yscale("symlog")
    ax[2].set_title("mean sample cost")
    for a in ax:
        a.set_xlabel("iteration")
        a.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    p1 = out / "learning.png"
    fig.savefig(p1, dpi=90)
    plt.close(fig)

    conds = sorted({k.split("_c")[-1] for k in rows[0] if k.startswith("kl_prior_c")}, key=int)
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6))
    for c in conds:
        ax[0].plot(it, col(f"kl_prior_c{c}") / np.maximum(col(f"eps_c{c}"), 1e-12), label=f"cond {c}")
        ax[1].plot(it, col(f"omega_c{c}"), label=f"omega {c}")
        ax[1].plot(it, col(f"nu_c{c}"), "--", label=f"nu {c}")
        ax[2].plot(it, col(f"step_mult_c{c}"), label=f"cond {c}")
    ax[0].axhline(1.0, color="k", lw=0.8)
    ax[0].set_title("KL(p || pbar) / eps")
    ax[1].set_title("dualist multipliers")
    ax[2].set_title("step multiplier")
    for a in ax:
        a.set_xlabel("iteration")
        a.grid(alpha=0.3)
        a.legend(fontsize=6)
    fig.tight_layout()
    p2 = out / "constraints.png"
    fig.savefig(p2, dpi=90)
    plt.close(fig)
    return [p1, p2]
