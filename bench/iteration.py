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
    args = ap.parse_args(argv)

    from hydra import compose, initialize_config_dir

    from dgps.config import to_typed
    from dgps.mdgps import PhaseTimer, build, initial_state, iteration
    from dgps.policy import make_optimizer
    from dgps.train import CONF_DIR

    with initialize_config_dir(config_dir=CONF_DIR, version_base=None):
        cfg = to_typed(compose(config_name="config", overrides=[
            f"task={args.task}", f"algo={args.algo}", f"dynamics={args.dynamics}", f"device={args.device}",
            f"horizon={args.horizon}", "progress=false", "record=false", *args.overrides]))
    comp = build(cfg)
    opt = make_optimizer(comp.policy, lr=cfg.task.policy.lr)
    gen = torch.Generator().manual_seed(0)
    st = initial_state(comp)
    per_iter = []
    for _ in range(args.iterations):
        timer = PhaseTimer()
        st, _out = iteration(comp, st, opt, gen, timer)
        per_iter.append(dict(timer.seconds))
    phases = list(per_iter[-1].keys())
    dev = torch.cuda.get_device_name() if args.device.startswith("cuda") else platform.processor() or "cpu"
    print(f"# bench.iteration: task={args.task} algo={args.algo} dynamics={args.dynamics} T={cfg.horizon} "
          f"M={comp.task.n_train} N={cfg.samples} device={args.device} ({dev}), torch {torch.__version__}, "
          f"threads={torch.get_num_threads()}")
    later = per_iter[1:] or per_iter
    print(f"{'phase':<16}{'first iter [s]':>16}{'median later [s]':>18}{'share':>8}")
    total_med = statistics.median(sum(d.values()) for d in later)
    for p in phases:
        med = statistics.median(d.get(p, 0.0) for d in later)
        print(f"{p:<16}{per_iter[0].get(p, 0.0):>16.3f}{med:>18.3f}{med / total_med:>8.1%}")
    print(f"{'total':<16}{sum(per_iter[0].values()):>16.3f}{total_med:>18.3f}{1:>8.0%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
