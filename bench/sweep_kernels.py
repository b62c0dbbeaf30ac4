"""The fused LQG sweep's two kernels side by side: a thread per candidate (`accel.sweep=warp`,
dgps/lqg/_sweep_kernels.py) against a thread block per candidate (`accel.sweep=warp_tiles`,
dgps/lqg/_sweep_tiles.py).

    python -m bench.sweep_kernels [--device cpu|cuda] [--sizes 4,64,1024] [--candidates 8]
                                  [--block-dims 32,64,128] [--dX 12] [--dU 3] [--T 500] [--reps 5]
                                  [--solve]

For each number of conditions M (the planted problem of bench/lqg: `tests.lqg_problems.random_problem`,
seed 0), one sweep of M x candidates multiplier sets is launched per kernel, in rounds that
alternate the kernels (thread, tiles b1, tiles b2, ..., then the same again), after an untimed
launch that compiles. Printed: the device, each kernel's median seconds per sweep, its ratio to
the thread kernel (above 1: faster than the thread kernel) and the largest relative difference of
its KLs and expected costs from the thread kernel's. `--solve` adds one whole `dualist_update` per
backend and M (the Newton search; sweeps, wall time, the same ratio).
"""
from __future__ import annotations

import argparse
import statistics
import time


def _sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.sweep_kernels", description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", default="4,64,1024", help="numbers of conditions M")
    ap.add_argument("--candidates", type=int, default=8, help="multiplier sets per condition")
    ap.add_argument("--block-dims", default="32,64,128", help="threads per candidate of the block kernel")
    ap.add_argument("--dX", type=int, default=12)
    ap.add_argument("--dU", type=int, default=3)
    ap.add_argument("--T", type=int, default=500)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--solve", action="store_true", help="also time one dualist_update per backend")
    a = ap.parse_args(argv)
    for name, v in (("--candidates", a.candidates), ("--reps", a.reps), ("--T", a.T)):
        if v < 1:
            raise SystemExit(f"{name}: must be >= 1, got {v}")

    import torch

    from dgps.lqg import dualist_update
    from dgps.lqg.fused import FusedSweep
    from tests.lqg_problems import random_problem

    dev = torch.device(a.device)
    sizes = [int(s) for s in a.sizes.split(",")]
    blocks = [int(b) for b in a.block_dims.split(",")]
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu"
    print(f"device: {name} ({a.device}); planted problem dX={a.dX} dU={a.dU} T={a.T}, "
          f"{a.candidates} candidates per condition, {a.reps} rounds, medians")
    print(f"{'M':>6} {'kernel':>12} {'s / sweep':>10} {'thread / this':>14} {'max rel diff':>13}")
    for M in sizes:
        dyn, cost, prior, good, bad = (o.to(dev) for o in random_problem(M=M, T=a.T, dX=a.dX, dU=a.dU, seed=0))
        refs = [prior, good, bad]
        g = torch.Generator().manual_seed(M)
        P = M * a.candidates
        cand_m = torch.arange(M).repeat_interleave(a.candidates).to(dev)
        # eta large enough that Q_uu stays positive definite: every candidate runs to t = 0
        eta = torch.exp(1 + torch.rand(P, generator=g, dtype=torch.float64))
        # omega = nu = 0.05, so D = eta + omega - nu = eta; term weights [1, eta, omega, -nu] / D
        w = torch.stack([torch.ones(P, dtype=torch.float64), eta, torch.full((P,), 0.05, dtype=torch.float64),
                         torch.full((P,), -0.05, dtype=torch.float64)], -1) / eta[:, None]
        w, valid = w.to(dev), torch.ones(P, dtype=torch.bool, device=dev)
        arms = {"thread": FusedSweep(dyn, cost, refs)}
        for b in blocks:
            arms[f"tiles b{b}"] = FusedSweep(dyn, cost, refs, kernel="tiles", block_dim=b)
        out = {k: s.run(cand_m, w, valid) for k, s in arms.items()}  # compiles
        times = {k: [] for k in arms}
        for r in range(a.reps):
            for k in (list(arms) if r % 2 == 0 else list(arms)[::-1]):
                _sync(a.device)
                t0 = time.perf_counter()
                arms[k].run(cand_m, w, valid)
                _sync(a.device)
                times[k].append(time.perf_counter() - t0)
        base = statistics.median(times["thread"])
        ref_kl, ref_cost, ref_ok = out["thread"][:3]
        for k in arms:
            kl, c, ok = out[k][:3]
            rel = max(float(((kl - ref_kl).abs() / ref_kl.abs().clamp_min(1e-12)).max()),
                      float(((c - ref_cost).abs() / ref_cost.abs().clamp_min(1e-12)).max()))
            flag = "" if torch.equal(ok, ref_ok) else "  ok flags differ"
            med = statistics.median(times[k])
            print(f"{M:>6} {k:>12} {med:>10.4f} {base / med:>14.2f} {rel:>13.1e}{flag}", flush=True)
        if a.solve:
            kw = dict(eps=torch.full((M,), 2.0, dtype=torch.float64, device=dev),
                      chi=torch.full((M,), 15.0, dtype=torch.float64, device=dev),
                      xi=torch.full((M,), 40.0, dtype=torch.float64, device=dev), infeasible="cap")
            res = {}
            for backend in ("warp", "warp_tiles", "warp", "warp_tiles"):  # the first two compile
                _sync(a.device)
                t0 = time.perf_counter()
                r = dualist_update(dyn, cost, prior, good, bad, backend=backend, **kw)
                _sync(a.device)
                res[backend] = (time.perf_counter() - t0, r)
            (tw, rw), (tt, rt) = res["warp"], res["warp_tiles"]
            d = float(((rw.eta - rt.eta).abs() / rw.eta.abs()).max())
            print(f"{M:>6} {'solve':>12}  warp {tw:.3f} s ({rw.n_passes} sweeps), warp_tiles {tt:.3f} s "
                  f"({rt.n_passes} sweeps): {tw / tt:.2f}x; max rel diff of eta {d:.1e}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
