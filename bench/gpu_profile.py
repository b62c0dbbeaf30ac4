"""Where a D-MDGPS iteration spends its time on the GPU: the kernels' share of the wall time.

    python -m bench.gpu_profile [--task planar3] [--conditions 4] [--warmup 2]

Runs `--warmup` iterations (kernel compilation, allocator), then one iteration under
torch.profiler with CPU and CUDA activities (CUPTI sees every kernel of the process, Warp's
included) and prints: wall time per phase, the summed time of the GPU kernels, its share of
the wall time, and the top kernels and CPU-side ops.
"""
from __future__ import annotations

import argparse
import sys
import time

import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.gpu_profile", description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="planar3")
    ap.add_argument("--algo", default="dmdgps")
    ap.add_argument("--conditions", type=int, default=4)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--top", type=int, default=12)
    a = ap.parse_args(argv)
    if not torch.cuda.is_available():
        print("(skipped: CUDA not available)")
        return 0
    from torch.profiler import ProfilerActivity, profile

    from bench.iteration import _replicated
    from dgps.config import compose
    from dgps.algo.components import build
    from dgps.algo.mdgps import initial_state, iteration
    from dgps.run.callbacks import PhaseTimer
    from dgps.policy.network import make_optimizer

    cfg = compose([f"task={a.task}", f"algo={a.algo}", "device=cuda", "progress=false", "record=false"])
    comp = build(_replicated(cfg, a.conditions))
    opt = make_optimizer(comp.policy, lr=cfg.task.policy.lr)
    gen = torch.Generator().manual_seed(0)
    st = initial_state(comp)
    for _ in range(a.warmup):
        st, _ = iteration(comp, st, opt, gen, PhaseTimer())
    torch.cuda.synchronize()
    timer = PhaseTimer()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        t0 = time.perf_counter()
        st, _ = iteration(comp, st, opt, gen, timer)
        torch.cuda.synchronize()
        wall = time.perf_counter() - t0
    kernels = [e for e in prof.key_averages() if getattr(e, "self_device_time_total", 0) > 0]
    gpu_us = sum(e.self_device_time_total for e in kernels)
    print(f"# bench.gpu_profile: {a.task} {a.algo} M={a.conditions} on {torch.cuda.get_device_name()}"
          f", torch {torch.__version__}; one iteration after {a.warmup} warm-up iterations")
    print(f"wall {wall:.3f} s; GPU kernels {gpu_us / 1e6:.3f} s ({gpu_us / 1e6 / wall:.1%} of the wall)")
    print("phase seconds: " + ", ".join(f"{k}{'*' if k in timer.background else ''} {v:.3f}"
                                        for k, v in timer.seconds.items()))
    if timer.background:
        print("(* ran in the pipeline thread during the previous, unprofiled iteration; the profiled"
              " window holds the next iteration's instead)")
    print(f"\n{'top GPU kernels':60s} {'calls':>8s} {'GPU s':>8s}")
    for e in sorted(kernels, key=lambda e: -e.self_device_time_total)[:a.top]:
        print(f"{e.key[:60]:60s} {e.count:8d} {e.self_device_time_total / 1e6:8.3f}")
    cpu = sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[:a.top]
    print(f"\n{'top CPU-side ops (self time)':60s} {'calls':>8s} {'CPU s':>8s}")
    for e in cpu:
        print(f"{e.key[:60]:60s} {e.count:8d} {e.self_cpu_time_total / 1e6:8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
