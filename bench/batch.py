"""Seconds per iteration of S runs trained alone against S runs in one lockstep batch.

`python -m bench.batch [--device cpu] [--task planar3] [--seeds 0-1] [--variants mdgps,bmdgps,dmdgps]
[--iterations 4] [--overrides ...]`

In one process, on the same runs (every variant x seed, each built afresh per arm): "alone" runs
each run's `dgps.algo.mdgps.iteration` in turn; "batch each" is
`dgps.algo.lockstep.lockstep_iteration` with step 9 per run (bitwise the runs alone); "batch
stacked" with step 9 of all runs in one Adam loop. Printed: the device, then per arm the median
over iterations 1.. (iteration 0 also trains the policy on the initial controllers) of the seconds
per iteration of all S runs together and per phase, and each arm's ratio to "alone". The arms run
one after another (alone, each, stacked, then stacked, each, alone: ABCCBA), every median over
both passes. Every arm runs with the config's pipeline (--pipeline true, the default: on the CPU
steps 3-4 of the next iteration beside steps 9-10, phases marked '*', out of the total) or
without.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch


def main(argv=None) -> int:
    from dgps.batch import parse_seeds

    ap = argparse.ArgumentParser(prog="python -m bench.batch", description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--task", default="planar3")
    ap.add_argument("--seeds", default="0-1")
    ap.add_argument("--variants", default="mdgps,bmdgps,dmdgps", help="comma list of algo= options")
    ap.add_argument("--iterations", type=int, default=4)
    ap.add_argument("--pipeline", choices=("true", "false"), default="true",
                    help="every arm with the config's pipeline (CPU: steps 3-4 of k+1 beside steps 9-10; default) "
                         "or without")
    ap.add_argument("--overrides", nargs="*", default=[])
    args = ap.parse_args(argv)
    if args.iterations < 2:
        ap.error(f"--iterations: must be >= 2 (iteration 0 is reported apart), got {args.iterations}")
    try:
        seeds = parse_seeds(args.seeds)
    except ValueError as e:
        ap.error(f"--seeds: {e}")
    from dgps.config import compose
    from dgps.run.console import quiet_warp

    quiet_warp()
    cfgs = [compose([f"task={args.task}", f"algo={v}", f"seed={s}", f"device={args.device}", f"pipeline={args.pipeline}",
                     "progress=false", "record=false", f"iterations={args.iterations}", *args.overrides])
            for v in args.variants.split(",") for s in seeds]
    arms = {"alone": None, "batch each": "each", "batch stacked": "stacked"}
    per_arm: dict[str, list[dict]] = {a: [] for a in arms}
    for name in [*arms, *reversed(arms)]:
        per_arm[name] += _time(cfgs, args.iterations, arms[name], args.device)[1:]
    dev = torch.cuda.get_device_name() if args.device.startswith("cuda") else _cpu_name()
    c0 = cfgs[0]
    print(f"# bench.batch: task={args.task} variants={args.variants} seeds={args.seeds} (S = {len(cfgs)} runs), "
          f"T={c0.horizon} N={c0.samples}, device={args.device} ({dev}), torch {torch.__version__}, "
          f"threads={torch.get_num_threads()}; medians over iterations 1-{args.iterations - 1} of two passes")
    phases = list(dict.fromkeys(p for rows in per_arm.values() for d in rows for p in d))
    med = {a: {p: statistics.median(d.get(p, 0.0) for d in rows) for p in phases} | {
        "total": statistics.median(_total(d) for d in rows)} for a, rows in per_arm.items()}
    names = list(arms)
    print(f"{'phase [s, all runs]':<22}" + "".join(f"{a:>15}" for a in names)
          + "".join(f"{a + ' / alone':>22}" for a in names[1:]))
    for p in [*phases, "total"]:
        base = med["alone"][p]
        print(f"{p:<22}" + "".join(f"{med[a][p]:>15.3f}" for a in names)
              + "".join(f"{(med[a][p] / base if base > 0 else float('nan')):>22.2f}" for a in names[1:]))
    print("per run and iteration: " + ", ".join(f"{a} {med[a]['total'] / len(cfgs):.3f} s" for a in names))
    if any(p.endswith("*") for p in phases):
        print("* ran in the pipeline thread beside the previous iteration's steps 9-10; not in the total "
              "(background_wait is)")
    return 0


def _total(d: dict) -> float:
    return sum(v for n, v in d.items() if not n.endswith("*"))


def _time(cfgs, iterations: int, supervised: str | None, device: str) -> list[dict]:
    """Seconds per phase of each iteration, summed over the runs (None: each run alone in turn)."""
    from dgps.algo.components import build
    from dgps.algo.lockstep import SUPERVISED, lockstep_iteration
    from dgps.algo.mdgps import initial_state, iteration
    from dgps.policy.network import make_optimizer
    from dgps.run.callbacks import PhaseTimer

    comps = [build(c) for c in cfgs]
    opts = [make_optimizer(c.policy, lr=c.cfg.task.policy.lr) for c in comps]
    gens = [torch.Generator().manual_seed(c.cfg.seed) for c in comps]
    states = [initial_state(c) for c in comps]
    out = []
    for _ in range(iterations):
        if supervised is None:
            total: dict[str, float] = {}
            for r, c in enumerate(comps):
                timer = PhaseTimer()
                states[r], _ = iteration(c, states[r], opts[r], gens[r], timer)
                for n, v in _marked(timer).items():
                    total[n] = total.get(n, 0.0) + v
        else:
            timer = PhaseTimer()
            t0 = time.perf_counter()
            res = lockstep_iteration(comps, states, opts, gens, timer, supervised=SUPERVISED[supervised])
            states = [st for st, _ in res]
            wall = time.perf_counter() - t0
            total = _marked(timer)
            total["other"] = wall - timer.total()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        out.append(total)
    return out


def _marked(timer) -> dict:
    """A timer's phases, those that ran in the pipeline thread marked with a '*'."""
    return {(f"{n}*" if n in timer.background else n): v for n, v in timer.seconds.items()}


def _cpu_name() -> str:
    import platform

    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "cpu"


if __name__ == "__main__":
    sys.exit(main())
