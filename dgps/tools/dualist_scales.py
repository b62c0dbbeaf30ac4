"""Where the dualist KLs get their size, at a task's first update:
`python -m dgps.tools.dualist_scales [overrides]` (Hydra overrides of dgps.train, e.g. task=arm7).

Prints KL(p || g) and KL(p || b), the mean over training conditions, split into the parts of
`dgps.algo.dualist_bounds.constraint_scales` (covariance, mean, feedback), for the authors' open-loop
fits with covariance `good_bad_cov` I measured from the initial controller p_i, and for the
re-centred plain MDGPS step of the relative bounds (`bounds=relative`), beside the authors'
chi T, xi T and the trust region eps. docs/design.md section 3.10 derives the numbers.
"""
from __future__ import annotations

import argparse

import torch

from dgps.config import compose
from dgps.algo.dualist_bounds import constraint_scales
from dgps.algo.good_bad import fit_good_bad, recentred_local, select_good_bad
from dgps.lqg import dualist_update
from dgps.algo.components import build
from dgps.algo.mdgps import collect, initial_state
from dgps.run.callbacks import PhaseTimer

__all__ = ["scales", "main"]


def scales(cfg) -> tuple[list[tuple[str, dict[str, float]]], dict[str, float]]:
    """[(label, {covariance, mean, feedback, total})], {chi_T, xi_T, eps} for the config `cfg`."""
    comp = build(cfg)
    st = initial_state(comp)
    samples, _, dyn, cost = collect(comp, st.local, 0, PhaseTimer())
    good_idx, bad_idx = select_good_bad(samples.cost, cfg.algo.n_good, cfg.algo.n_bad, samples.usable())
    T, a = cfg.horizon, cfg.algo
    eps = a.base_kl_step * T
    plain = dualist_update(dyn, cost, st.local, eps=eps, kl_tol=a.kl_tol, backend=comp.accel.sweep).policy
    c = a.good_bad_cov
    cases = (
        (f"KL(p_i || g), g open loop, {c:g} I (authors)", st.local, fit_good_bad(samples, good_idx, "open_loop", c, st.local)),
        (f"KL(p_i || b), b open loop, {c:g} I (authors)", st.local, fit_good_bad(samples, bad_idx, "open_loop", c, st.local)),
        ("KL(p_plain || g), g = p_plain re-centred (relative)", plain, recentred_local(samples, good_idx, plain)),
        ("KL(p_plain || b), b = p_plain re-centred (relative)", plain, recentred_local(samples, bad_idx, plain)),
    )
    rows = []
    for label, p, q in cases:
        parts = constraint_scales(p, q, dyn)
        rows.append((label, {k: float(v.mean()) for k, v in parts.items()}))
    return rows, {"chi_T": a.chi * T, "xi_T": a.xi * T, "eps": eps}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m dgps.tools.dualist_scales", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("overrides", nargs="*", metavar="key=value",
                    help="Hydra overrides of dgps.train's config (conf/), e.g. task=arm7 bounds=authors "
                         "samples=6 horizon=500 seed=0; record, figures and progress are off")
    return ap


def main(argv: list[str] | None = None) -> int:
    overrides = build_parser().parse_args(argv).overrides
    cfg = compose(["record=false", "figures=false", "progress=false", *overrides])
    torch.set_num_threads(max(1, int(cfg.threads)))
    rows, b = scales(cfg)
    print(f"# {cfg.task.name}, T = {cfg.horizon}, {cfg.samples} samples, first update; means over "
          f"{len(cfg.task.train)} training conditions [nats]")
    print("| KL | covariance | mean | feedback | total |\n|---|---|---|---|---|")
    for label, p in rows:
        print(f"| {label} | " + " | ".join(f"{p[k]:.3g}" for k in ("covariance", "mean", "feedback", "total")) + " |")
    print(f"\nthe authors' bounds: chi T = {b['chi_T']:g}, xi T = {b['xi_T']:g}; trust region eps = {b['eps']:g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
