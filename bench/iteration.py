"""Seconds per D-MDGPS iteration and per phase at the paper's size (T=500, 4 conditions, 6 samples).

`python -m bench.iteration [--device cpu] [--task planar3] [--iterations 4] [--algo dmdgps]`
prints the median over iterations (the first one, which also trains the policy on the initial
controllers and compiles kernels, is reported apart).

Side by side against a baseline (these machines are noisy: alternate, compare medians):
`--baseline-rev REV` runs that git revision (a temporary worktree) and `--baseline-overrides
pipeline=false` this checkout with other config overrides; `--rounds` alternating rounds of one
fresh process each, then a table of both medians per phase and their ratio.
"""
from __future__ import annotations

import argparse
import platform
import statistics
import sys

import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.iteration", description=__doc__)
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
    ap.add_argument("--baseline-rev", default=None,
                    help="git revision to time side by side with this checkout (temporary worktree)")
    ap.add_argument("--baseline-overrides", nargs="*", default=None,
                    help="config overrides of the side-by-side baseline, e.g. pipeline=false")
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds of the side-by-side mode")
    args = ap.parse_args(argv)
    if args.baseline_rev is not None or args.baseline_overrides is not None:
        if args.conditions:
            ap.error("--conditions: not with a baseline (one table at a time)")
        if args.rounds < 1:
            ap.error(f"--rounds: must be >= 1, got {args.rounds}")
        return side_by_side(args)
    if args.conditions:
        return scaling(args)

    cfg = _config(args)
    comp, per_iter = _phase_seconds(cfg, args.iterations, args.device)
    dev = _device_name(args.device)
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
    from dgps.config import compose

    return compose([f"task={args.task}", f"algo={args.algo}", f"dynamics={args.dynamics}",
                    f"device={args.device}", f"horizon={args.horizon}", "progress=false", "record=false",
                    *args.overrides])


def _phase_seconds(cfg, iterations: int, device: str):
    """(components, [seconds per phase of each iteration]) of `iterations` loop iterations."""
    from dgps.algo.components import build
    from dgps.algo.mdgps import initial_state, iteration
    from dgps.run.callbacks import PhaseTimer
    from dgps.policy.network import make_optimizer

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


def _device_name(device: str) -> str:
    return torch.cuda.get_device_name() if device.startswith("cuda") else platform.processor() or "cpu"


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
    dev = _device_name(args.device)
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


def _parse_table(out: str) -> dict[str, float]:
    """{phase: median seconds} from the table this module prints (any revision: name, first,
    median, share); the total under "total"."""
    rows, on = {}, False
    for line in out.splitlines():
        parts = line.split()
        if parts[:1] == ["phase"]:
            on = True
        elif on and len(parts) >= 3:
            try:
                rows[parts[0]] = float(parts[2])
            except ValueError:
                continue
            if parts[0] == "total":
                break
    if "total" not in rows:
        raise RuntimeError(f"bench.iteration: no table in the output:\n{out[-2000:]}")
    return rows



def _alternate(args, runs: dict, results: dict, root, tmp, common: list) -> None:
    """args.rounds rounds, each a fresh process per variant in `runs` ({name: (tree, overrides)})."""
    import os
    import subprocess

    for r in range(args.rounds):
        for name, (cwd, ov) in runs.items():
            env = dict(os.environ, PYTHONPATH=str(cwd),
                       WARP_CACHE_PATH=str(tmp / "warp_baseline") if cwd != root
                       else os.environ.get("WARP_CACHE_PATH", str(root / ".cache" / "warp")))
            cmd = [sys.executable, "-m", "bench.iteration", *common] + (["--overrides", *ov] if ov else [])
            p = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True)
            if p.returncode != 0:
                raise RuntimeError(f"{name}: {' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
            results[name].append(_parse_table(p.stdout))
            print(f"round {r + 1}/{args.rounds}, {name}: {results[name][-1]['total']:.3f} s per iteration",
                  flush=True)


def side_by_side(args) -> int:
    import shutil
    import tempfile
    from contextlib import nullcontext
    from pathlib import Path

    from bench.worktree import revision_tree

    root = Path(__file__).resolve().parents[1]
    common = ["--device", args.device, "--task", args.task, "--algo", args.algo, "--dynamics", args.dynamics,
              "--iterations", str(args.iterations), "--horizon", str(args.horizon)]
    tmp = Path(tempfile.mkdtemp(prefix="dgps-bench-"))
    label = "baseline (" + " ".join(args.baseline_overrides or []) + ")"
    if args.baseline_rev is not None:
        label = f"baseline {args.baseline_rev}"
    tree = revision_tree(root, args.baseline_rev, tmp) if args.baseline_rev is not None else nullcontext(root)
    try:
        with tree as base_dir:
            runs = {"baseline": (base_dir, [*args.overrides, *(args.baseline_overrides or [])]),
                    "this checkout": (root, args.overrides)}
            results = {name: [] for name in runs}
            _alternate(args, runs, results, root, tmp, common)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    dev = _device_name(args.device)
    print(f"# bench.iteration side by side: task={args.task} algo={args.algo} T={args.horizon} device={args.device} "
          f"({dev}); {args.rounds} alternating rounds, each the median of iterations 2..{args.iterations}; "
          f"baseline = {label}")
    phases = list(dict.fromkeys(p.rstrip("*") for res in results.values() for d in res for p in d))
    phases = [p for p in phases if p != "total"] + ["total"]
    print(f"{'phase':<16}{'baseline [s]':>14}{'this [s]':>12}{'ratio':>8}   rounds (baseline | this)")

    def val(d, p):  # a phase's own row (0 in later iterations when pipelined) plus its "*" row
        return d.get(p, 0.0) + d.get(p + "*", 0.0)

    for p in phases:
        b = [val(d, p) for d in results["baseline"]]
        c = [val(d, p) for d in results["this checkout"]]
        mb, mc = statistics.median(b), statistics.median(c)
        ratio = f"{mb / mc:.2f}x" if mc > 0 else "-"
        star = "*" if any(p + "*" in d for res in results.values() for d in res) else ""
        print(f"{p + star:<16}{mb:>14.3f}{mc:>12.3f}{ratio:>8}   "
              + " ".join(f"{v:.3f}" for v in b) + " | " + " ".join(f"{v:.3f}" for v in c))
    print("ratio = baseline / this (above 1: this checkout is faster); * ran in the pipeline thread in at "
          "least one of them, not in its total")
    return 0


if __name__ == "__main__":
    sys.exit(main())
