"""Benchmark of the reaching cost (`dgps.task.cost.ReachingCost`): expansion and distance timings.

`python -m bench.cost [--device cpu] [--repeat 5] [--M 4] [--N 6] [--T 500]` prints, for planar3
(the paper's cost: conf/task/planar3.yaml with preset=paper) and arm7 (conf/task/arm7.yaml's
Lorentzian cost), on M x N x T random float64 points (the paper's size by default): the quadratic
expansion averaged over the samples (what the loop uses) and per sample, the total cost, the
analytic signed distance (min and median of --repeat runs after an untimed warm-up), and one
python-fcl distance query of the same points for comparison.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace

import torch

from dgps.config import compose
from dgps.task.cost import ReachingCost, StateLayout


def _timed(fn, repeat: int, device: torch.device) -> tuple[float, float]:
    """(min, median) seconds of `repeat` calls of fn after one untimed warm-up (tracing, kernels)."""
    fn()
    ts = []
    for _ in range(repeat):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        ts.append(time.perf_counter() - t0)
    return min(ts), sorted(ts)[len(ts) // 2]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.cost", description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--M", type=int, default=4)
    ap.add_argument("--N", type=int, default=6)
    ap.add_argument("--T", type=int, default=500)
    a, _ = ap.parse_known_args(argv)
    dev = torch.device(a.device)

    g = torch.Generator().manual_seed(0)
    print(f"device {dev}, M={a.M} N={a.N} T={a.T} ({a.M * a.N * a.T} points), float64; min / median s")
    for name, lay, overrides in (("planar3", StateLayout(3, True), ["task=planar3", "preset=paper"]),
                                 ("arm7", StateLayout(7, False), ["task=arm7"])):
        task = compose(overrides).task
        cfg, r, h = task.cost, task.obstacle_radius, task.obstacle_height
        cost = ReachingCost(cfg, lay, r, h)
        x = (0.2 * torch.randn(a.M, a.N, a.T, lay.dX, generator=g, dtype=torch.float64)).to(dev)
        u = torch.randn(a.M, a.N, a.T, lay.dU, generator=g, dtype=torch.float64).to(dev)
        for label, fn in (("expand (mean)", lambda: cost.expand(x, u)),
                          ("expand (per sample)", lambda: cost.expand(x, u, per_sample=True)),
                          ("total", lambda: cost.total(x, u)),
                          ("distance analytic", lambda: cost.distance(x))):
            tmin, tmed = _timed(fn, a.repeat, dev)
            print(f"{name:8s} {label:22s} {tmin:8.4f} {tmed:8.4f}")
        fcl_cost = ReachingCost(replace(cfg, distance="fcl"), lay, r, h)
        t0 = time.perf_counter()
        fcl_cost.distance(x)
        print(f"{name:8s} {'distance fcl (once)':22s} {time.perf_counter() - t0:8.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
