"""Do runs trained with step 9 stacked learn as the runs alone do? Two batch directories, seed by seed.

`python -m bench.batch_agreement A_DIR B_DIR [--names each,stacked] [--out FILE]`

A_DIR and B_DIR each hold the run directories one `python -m dgps.batch` command wrote (the same
variants and seeds, e.g. `--supervised each`, which is bitwise the runs alone, and `--supervised
stacked`); runs are paired by folder name. Printed (and written to --out as Markdown): per pair
the first iteration whose global-policy distance (final_dist_train) is below 0.10 m and 0.05 m
(never: the number of iterations the run has, one past its last, so a run that never reaches counts as slow) and the
cumulative safe-distance cost; over pairs the means, the paired mean difference B - A with its
95 % Student-t interval, and the +-15 % equivalence test of each (`dgps.tools.stats`); and the
mean learning curves with their intervals at every fifth iteration.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def _curves(d: Path) -> dict[str, dict[str, np.ndarray]]:
    from dgps.run.run_io import read_metrics_columns

    return {r.name: read_metrics_columns(r / "metrics.csv") for r in sorted(d.iterdir())
            if (r / "metrics.csv").is_file()}


def main(argv=None) -> int:
    from dgps.tools.stats import first_iteration_below, paired_equivalence, t_interval

    ap = argparse.ArgumentParser(prog="python -m bench.batch_agreement", description=__doc__.split("\n\n")[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--names", default="each,stacked")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    na, nb = args.names.split(",")
    A, B = _curves(Path(args.a)), _curves(Path(args.b))
    pairs = sorted(set(A) & set(B))
    if len(pairs) < 2:
        ap.error(f"need at least two runs in both directories with the same folder names, got {len(pairs)}")
    lines = [f"# {na} ({args.a}) against {nb} ({args.b}): {len(pairs)} paired runs", ""]

    def measures(c):
        d, n = c["final_dist_train"], len(c["final_dist_train"])
        it = c["iteration"]
        reach = {t: first_iteration_below(d, t, it) for t in (0.10, 0.05)}
        return {"to 0.10 m": n if reach[0.10] is None else reach[0.10],
                "to 0.05 m": n if reach[0.05] is None else reach[0.05],
                "cumulative safe cost": float(np.nansum(c["safe_cost_total"])),
                "final distance": float(d[-1])}

    ma, mb = {p: measures(A[p]) for p in pairs}, {p: measures(B[p]) for p in pairs}
    keys = list(ma[pairs[0]])
    lines += ["| run | " + " | ".join(f"{k} ({na} / {nb})" for k in keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for p in pairs:
        lines.append(f"| {p} | " + " | ".join(f"{ma[p][k]:.4g} / {mb[p][k]:.4g}" for k in keys) + " |")
    lines += ["", f"| measure | mean {na} | mean {nb} | {nb} - {na} [95 % CI] | +-15 % equivalence p (power) |",
              "|---|---|---|---|---|"]
    for k in keys:
        a = np.array([ma[p][k] for p in pairs])
        b = np.array([mb[p][k] for p in pairs])
        diff = t_interval(b - a)
        eq = paired_equivalence(b - a, 0.15 * abs(float(a.mean())))
        ci = "n/a" if diff.half_width is None else f"{diff.mean:+.3g} [{diff.lo:+.3g}, {diff.hi:+.3g}]"
        tost = "n/a" if eq is None else f"{eq['p']:.3f} ({eq['power']:.2f})"
        lines.append(f"| {k} | {a.mean():.4g} | {b.mean():.4g} | {ci} | {tost} |")
    n_it = min(len(A[p]["final_dist_train"]) for p in pairs)
    lines += ["", f"mean final_dist_train over runs [95 % CI], {na} against {nb}:", "",
              f"| iteration | {na} | {nb} |", "|---|---|---|"]
    for i in sorted(set(range(0, n_it, 5)) | {n_it - 1}):
        cells = []
        for C in (A, B):
            t = t_interval([C[p]["final_dist_train"][i] for p in pairs])
            cells.append(f"{t.mean:.3f} [{t.lo:.3f}, {t.hi:.3f}]")
        lines.append(f"| {i} | {cells[0]} | {cells[1]} |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
