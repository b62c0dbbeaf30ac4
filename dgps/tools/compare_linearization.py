"""Fitted and finite-difference against analytic linearization on the same samples:
`python -m dgps.tools.compare_linearization [--out DIR] task=planar3 [samples=6 horizon=500 seed=0]`.

Collects samples from the initial controller, fits `dynamics=fitted` (GMM + NIW),
`dynamics=analytic` (the simulator's exact Jacobians) and `dynamics=numdiff` (central differences
of the simulator's step, `dynamics.numdiff_eps`) on them, and reports per time step the relative
errors ||F_fit - F_an||_F / ||F_an||_F and ||F_nd - F_an||_F / ||F_an||_F and the one-step
prediction error of each model on held-out samples (drawn with other noise). Writes
comparison.csv, comparison.png and the config (config_resolved.yaml) into --out, by default
runs/<date>/<time>_<task>_<algo>_<dynamics>_s<seed> as dgps.train names a run directory.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import logging
import sys
from datetime import datetime
from pathlib import Path

import numpy as np
import torch

from dgps.config import ConfigError, compose
from dgps.run.run_io import write_resolved_config
from dgps.dynamics.analytic import AnalyticDynamics
from dgps.dynamics.numdiff import NumDiffDynamics
from dgps.algo.components import build
from dgps.algo.mdgps import initial_state
from dgps.task.sampling import sample_local

log = logging.getLogger("dgps.tools.compare_linearization")


def one_step_error(dyn, samples) -> torch.Tensor:
    """Mean over conditions and usable samples of ||x_{t+1} - (F_t z_t + f_t)|| per t: [T-1]."""
    x = samples.x.to(torch.float64)
    z = torch.cat([x, samples.u.to(torch.float64)], -1)[:, :, :-1]
    pred = (dyn.F[:, None, :-1] @ z.unsqueeze(-1)).squeeze(-1) + dyn.f[:, None, :-1]
    err = (x[:, :, 1:] - pred).norm(dim=-1)  # [M, N, T-1]
    ok = samples.usable()
    return (err * ok[..., None]).sum((0, 1)) / ok.sum().clamp_min(1)


def _rel_F_error(F, ref) -> torch.Tensor:
    """Mean over conditions of ||F_t - ref_t||_F / ||ref_t||_F per t: [T-1]."""
    F, ref = F[:, :-1], ref[:, :-1]
    return ((F - ref).flatten(-2).norm(dim=-1) / ref.flatten(-2).norm(dim=-1).clamp_min(1e-12)).mean(0)


def compare(cfg) -> dict[str, np.ndarray]:
    cfg.dynamics = dataclasses.replace(cfg.dynamics, kind="fitted")
    comp = build(cfg)
    d = cfg.dynamics
    args = (comp.sim, lambda q, qd, c: comp.task.state_jacobian(q, qd, c), comp.robot.n_joints, comp.train_ids)
    analytic = AnalyticDynamics(*args, cov_floor=d.cov_floor, task_rows=d.analytic_task_rows)
    numdiff = NumDiffDynamics(*args, cov_floor=d.cov_floor, task_rows=d.analytic_task_rows, eps=d.numdiff_eps)
    local = initial_state(comp).local
    train, _ = sample_local(comp, local, iteration=0)
    held, _ = sample_local(comp, local, iteration=1)  # other noise
    fitted_dyn = comp.dynamics_model.update(train)
    analytic_dyn = analytic.update(train)
    numdiff_dyn = numdiff.update(train)
    return {
        "t": np.arange(analytic_dyn.F.shape[1] - 1),
        "rel_F_error": _rel_F_error(fitted_dyn.F, analytic_dyn.F).cpu().numpy(),
        "rel_F_error_numdiff": _rel_F_error(numdiff_dyn.F, analytic_dyn.F).cpu().numpy(),
        "pred_error_fitted": one_step_error(fitted_dyn, held).cpu().numpy(),
        "pred_error_analytic": one_step_error(analytic_dyn, held).cpu().numpy(),
        "pred_error_numdiff": one_step_error(numdiff_dyn, held).cpu().numpy(),
    }


def report(res: dict[str, np.ndarray], out_dir: Path, rows: int = 10) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    T1 = len(res["t"])
    cols = [("rel_F_error", "|F_fit-F_an|/|F_an|", 22), ("rel_F_error_numdiff", "|F_nd-F_an|/|F_an|", 21),
            ("pred_error_fitted", "pred err fitted", 18), ("pred_error_analytic", "pred err analytic", 20),
            ("pred_error_numdiff", "pred err numdiff", 19)]
    print(f"{'t':>6}" + "".join(f"{title:>{w}}" for _, title, w in cols))
    for t in np.unique(np.linspace(0, T1 - 1, rows).astype(int)):
        print(f"{t:>6}" + "".join(f"{res[k][t]:>{w}.3e}" for k, _, w in cols))
    print(f"{'mean':>6}" + "".join(f"{res[k].mean():>{w}.3e}" for k, _, w in cols))
    with open(out_dir / "comparison.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(list(res))
        w.writerows(zip(*res.values()))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(11, 3.6))
    ax[0].semilogy(res["t"], res["rel_F_error"], label="fitted")
    ax[0].semilogy(res["t"], res["rel_F_error_numdiff"], label="numdiff")
    ax[0].set_title("relative error of F_t against analytic")
    ax[0].legend()
    ax[1].semilogy(res["t"], res["pred_error_fitted"], label="fitted (GMM + NIW)")
    ax[1].semilogy(res["t"], res["pred_error_analytic"], label="analytic (exact Jacobians)")
    ax[1].semilogy(res["t"], res["pred_error_numdiff"], label="numdiff (central differences)", linestyle="--")
    ax[1].set_title("one-step prediction error on held-out samples")
    ax[1].legend()
    for a in ax:
        a.set_xlabel("time step t")
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_dir / "comparison.png", dpi=90)
    plt.close(fig)


def default_out(cfg) -> Path:
    """runs/<date>/<time>_<task>_<algo>_<dynamics>_s<seed>: the folder the tool wrote into when it
    was a Hydra app (conf/config.yaml's hydra.run.dir), relative to the working directory."""
    now = datetime.now()
    return (Path("runs") / f"{now:%Y-%m-%d}"
            / f"{now:%H-%M-%S}_{cfg.task.name}_{cfg.algo.name}_{cfg.dynamics.kind}_s{cfg.seed}")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m dgps.tools.compare_linearization", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("overrides", nargs="*", metavar="key=value",
                    help="Hydra overrides of dgps.train's config (conf/), e.g. task=arm7 samples=6 horizon=500 "
                         "seed=0 dynamics.numdiff_eps=1e-5 dynamics.analytic_task_rows=delta; the samples are "
                         "fitted with every dynamics model whatever dynamics= says")
    ap.add_argument("--out", type=Path, default=None,
                    help="output folder (default runs/<date>/<time>_<task>_<algo>_<dynamics>_s<seed>)")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    a = ap.parse_args(argv)
    hydra_keys = [o for o in a.overrides if o.lstrip("+~").startswith(("hydra.", "hydra/"))]
    if hydra_keys:  # compose() would drop them without a word
        ap.error(f"{hydra_keys[0]!r}: this tool composes conf/ without a Hydra run; give the output folder "
                 "with --out")
    try:
        cfg = compose(a.overrides)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return 2
    out = a.out if a.out is not None else default_out(cfg)
    out.mkdir(parents=True, exist_ok=True)
    write_resolved_config(out, cfg)  # before compare(), which sets dynamics.kind = fitted
    report(compare(cfg), out)
    print(f"wrote {out / 'comparison.csv'} and {out / 'comparison.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
