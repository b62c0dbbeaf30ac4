"""A/B of variants of the fused LQG sweep kernel, interleaved in one process.

    python -m bench.sweep_ab [VARIANT[:OPTIONS] ...] [--reps 15]

VARIANT is `current` (dgps/lqg/_sweep_kernels.py as it is) or the path of a modified copy of
that file; OPTIONS a Python dict of Warp module options applied on top, e.g.
`current:{'optimization_level':2}`. With no variant given it compares the kernel at Warp's CPU
default (-O2) against the committed options. Each variant gets its own Warp module; the launches
alternate (A B C A B C ...) on the planted problem of bench/lqg (64 candidates per launch, one
thread), timed by thread CPU time, and each variant's outputs are checked bitwise against the
first variant's.

Why interleaved: on the shared 2-core development machine, timing two kernels in separate
processes varied by +-25 % from run to run (`current` against itself included), which hid
effects of 10-20 %. In one process the ratio of `current` to itself stays within 1 %.
"""
from __future__ import annotations

import argparse
import ast
import importlib.util
import os
import statistics
import sys
import tempfile
import time

SOURCE = os.path.join(os.path.dirname(__file__), "..", "dgps", "lqg", "_sweep_kernels.py")


def _load_variant(path: str, tag: str, tmp: str):
    """The variant's `build`, its Warp module renamed so that variants do not share a module
    (Warp reads kernel source from files, so the renamed copy is written to `tmp`)."""
    src = open(path).read()
    old = 'wp.get_module(f"dgps_lqg_sweep_x'
    if old not in src:
        raise ValueError(f"{path}: expected `{old}...` (a copy of dgps/lqg/_sweep_kernels.py)")
    src = src.replace(old, f'wp.get_module(f"{tag}_dgps_lqg_sweep_x')
    gen = os.path.join(tmp, f"{tag}.py")
    with open(gen, "w") as f:
        f.write(src)
    spec = importlib.util.spec_from_file_location(tag, gen)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.build


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.sweep_ab", description=__doc__.split("\n")[0])
    ap.add_argument("variants", nargs="*")
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--omega", type=float, default=0.05, help="omega of every candidate")
    ap.add_argument("--nu", type=float, default=0.5, help="nu of every candidate (the loop's "
                    "warm pair has nu = 0, the eta-only search omega = nu = 0)")
    a = ap.parse_args(argv)
    variants = a.variants or ["current:{'optimization_level': 2}", "current"]

    import torch
    import warp as wp

    import dgps.lqg.dual as dual
    from bench.lqg import make_problem
    from dgps.lqg import _sweep_kernels, fused

    torch.set_num_threads(1)
    fused.set_cpu_threads(1)
    prob, eps, chi, xi = make_problem(4, "cpu")
    eta = torch.logspace(-1, 1.5, 16, dtype=torch.float64).expand(4, 16).contiguous()
    omega, nu = torch.full_like(eta, a.omega), torch.full_like(eta, a.nu)
    print(f"# bench.sweep_ab  torch {torch.__version__}  warp {wp.__version__}  device cpu  one "
          f"thread; 64 candidates per launch (planted problem of bench.lqg, omega {a.omega}, nu "
          f"{a.nu}), {a.reps} rounds")
    problems, outputs = [], []
    real_build = _sweep_kernels.build
    with tempfile.TemporaryDirectory() as tmp:
        try:
            for i, spec in enumerate(variants):
                path, _, opts = spec.partition(":")
                _sweep_kernels.build = _load_variant(SOURCE if path == "current" else path,
                                                     f"v{i}", tmp)
                p = dual._Problem(*prob, eps, chi, xi, backend="warp")
                if opts:
                    wp.set_module_options(ast.literal_eval(opts), module=p.sweep.fused.k.module)
                outputs.append(p.evaluate(eta, omega, nu, want_policy=False)[0])  # compile, load
                problems.append(p)
        finally:
            _sweep_kernels.build = real_build
        times = [[] for _ in problems]
        for _ in range(a.reps):
            for i, p in enumerate(problems):
                t0 = time.thread_time()
                p.evaluate(eta, omega, nu, want_policy=False)
                times[i].append(time.thread_time() - t0)
    print(f"{'variant':44s} {'median ms':>10s} {'min ms':>8s} {'speed vs first':>15s} "
          f"{'bitwise = first':>16s}")
    for i, spec in enumerate(variants):
        ratio = statistics.median(b / t for b, t in zip(times[0], times[i]))
        same = all(torch.equal(outputs[0][k], outputs[i][k]) for k in outputs[0])
        print(f"{spec[:44]:44s} {statistics.median(times[i]) * 1e3:10.1f} "
              f"{min(times[i]) * 1e3:8.1f} {ratio:15.3f} {str(same):>16s}")
    print("# speed vs first: median over rounds of (first's time / this variant's time)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
