"""Seconds per D-MDGPS iteration and per phase at the paper's size (T=500, 4 conditions, 6 samples).

`python -m bench.iteration [--device cpu] [--task planar3] [--iterations 4] [--algo dmdgps]`
prints the median over iterations (the first one, which also trains the policy on the initial
controllers and compiles kernels, is reported apart).
"""
from __future__ import annotations

import argparse
import platform
import statistics
import sys

import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--task", default="planar3")
    ap.add_argument("--algo", default="dmdgps")
    ap.add_argument("--dynamics", default="fitted")
    ap.add_argument("--iterations", type=int, default=4)
    ap.add_argument("--horizon", type=int, default=500)
    ap.add_argument("--overrides", nargs="*", default=[])
    ap.add_argument("--conditions", default="",
                    help="comma list of training-condition counts for a scaling table (the task's "
                         "conditions cycled, each copy's target shifted by a few mm), e.g. 4,64,1024")
    args = ap.parse_args(argv)
    if args.conditions:
        return scaling(args)

    cfg = _config(args)
    comp, per_iter = _phase_seconds(cfg, args.iterations, args.device)
    dev = torch.cuda.get_device_name() if args.device.startswith("cuda") else platform.processor() or "cpu"
    print(f"# bench.iteration: task={args.task} algo={args.algo} dynamics={args.dynamics} T={cfg.horizon} "
          f"M={comp.task.n_train} N={cfg.samples} device={args.device} ({dev}), torch {torch.__version__}, "
          f"threads={torch.get_num_threads()}")
    later = per_iter[1:] or per_iter
    phases = list(dict.fromkeys(p for d in per_iter for p in d))
    print(f"{'phase':<16}{'first iter [s]':>16}{'median later [s]':>18}{'share':>8}")
    total_med = statistics.median(_total(d) for d in later)
    for p in phases:
        med = statistics.median(d.get(p, 0.0) for d in later)
        share = "" if p.endswith("*") else f"{med / total_med:.1%}"
        print(f"{p:<16}{per_iter[0].get(p, 0.0):>16.3f}{med:>18.3f}{share:>8}")
    print(f"{'total':<16}{_total(per_iter[0]):>16.3f}{total_med:>18.3f}{1:>8.0%}")
    if any(p.endswith("*") for p in phases):
        print("* ran in the pipeline thread beside the previous iteration's supervised step and evaluation "
              "(pipeline=true); not in the total, the wait for it (background_wait) is")
    return 0


def _config(args):
    """The typed run config of the benchmark's arguments."""
    from hydra import compose, initialize_config_dir

    from dgps.config import to_typed
    from dgps.train import CONF_DIR

    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        return to_typed(compose(config_name="config", overrides=[
            f"task={args.task}", f"algo={args.algo}", f"dynamics={args.dynamics}",
            f"device={args.device}", f"horizon={args.horizon}", "progress=false", "record=false",
            *args.overrides]))


def _phase_seconds(cfg, iterations: int, device: str):
    """(components, [seconds per phase of each iteration]) of `iterations` loop iterations."""
    from dgps.mdgps import PhaseTimer, build, initial_state, iteration
    from dgps.policy import make_optimizer

    comp = build(cfg)
    opt = make_optimizer(comp.policy, lr=cfg.task.policy.lr)
    gen = torch.Generator().manual_seed(0)
    st = initial_state(comp)
    per_iter = []
    for _ in range(iterations):
        timer = PhaseTimer()
        st, _out = iteration(comp, st, opt, gen, timer)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        # phases that ran in the pipeline thread (beside the previous iteration) are shown with a
        # "*" and left out of the total; the wait for that thread is in it
        per_iter.append({(f"{n}*" if n in timer.background else n): v for n, v in timer.seconds.items()})
    return comp, per_iter


def _total(d: dict) -> float:
    return sum(v for n, v in d.items() if not n.endswith("*"))


def _replicated(cfg, n: int):
    """cfg with n training conditions: the task's own cycled, copy j's target moved by j mm
    along a direction that turns with j (distinct conditions of the same difficulty)."""
    import copy
    import math

    base = cfg.task.train
    out = []
    for j in range(n):
        c = copy.deepcopy(base[j % len(base)])
        r, a = 0.001 * (j // len(base)), 2.4 * j
        c.target[0] += r * math.cos(a)
        c.target[1] += r * math.sin(a)
        out.append(c)
    cfg.task.train = out
    return cfg


def scaling(args) -> int:
    """Seconds per iteration (median of the later ones) and per phase against the number of
    training conditions; each row is printed as soon as it is measured (a run that dies at a
    large M keeps the smaller rows), with the first iteration and the peak memory."""
    dev = torch.cuda.get_device_name() if args.device.startswith("cuda") else platform.processor() or "cpu"
    header = False
    for n in [int(v) for v in args.conditions.split(",") if v]:
        cfg = _config(args)
        if args.device.startswith("cuda"):
            torch.cuda.reset_peak_memory_stats()
        _comp, per_iter = _phase_seconds(_replicated(cfg, n), args.iterations, args.device)
        later = per_iter[1:] or per_iter
        med = {p: statistics.median(d.get(p, 0.0) for d in later) for p in per_iter[-1]}
        tot = statistics.median(_total(d) for d in later)
        if args.device.startswith("cuda"):
            peak = torch.cuda.max_memory_allocated() / 2**30
        else:
            import resource
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # kB -> GiB, process peak
        if not header:
            print(f"# bench.iteration scaling: task={args.task} algo={args.algo} T={args.horizon} "
                  f"N={cfg.samples} device={args.device} ({dev}), median of iterations 2..{args.iterations}"
                  f"; peak memory: {'GPU allocated' if args.device.startswith('cuda') else 'process RSS so far'}")
            print(f"{'M':>6}{'total [s]':>11}{'first [s]':>11}{'peak GiB':>10}"
                  + "".join(f"{p[:13]:>14}" for p in med))
            header = True
        print(f"{n:>6}{tot:>11.3f}{_total(per_iter[0]):>11.3f}{peak:>10.2f}"
              + "".join(f"{med[p]:>14.3f}" for p in med), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
