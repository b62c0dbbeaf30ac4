"""`python -m bench.cuda_compile [--arch 90] [--cubin | --cpu] [--fast] [--only NAME,...]`: how long a fresh GPU
machine spends compiling the Warp modules that `pytest -m cuda` needs, predicted on a machine
without a GPU.

Warp compiles each module (all kernels of one `wp.get_module` name) on its first launch on a
device, and a fresh machine has an empty kernel cache. warp-lang ships NVRTC, so the CUDA
compile runs here: `wp.compile_aot_module(module, arch=90, use_ptx=True)` (Python code generation
+ NVRTC to sm_90 PTX), one module at a time, each into a fresh folder. `--cubin` compiles to
sm_90 CUBIN instead, which adds NVRTC's ptxas back end: the closer estimate of what the GPU
machine pays in all, since there the driver also turns PTX into SASS (about what ptxas costs).
Not counted: CUDA context and torch start-up, the driver's PTX JIT itself, the tests' run time.
A fresh machine also compiles, with Warp's clang, the CPU modules the tests compare against
(the same modules); `--cpu` times those instead (each into a fresh folder, not the kernel cache).

The table lists each module with the cuda-marked tests that load it (found by running the tests'
CPU twins under a hook on `warp.Module.load`); a module only slow tests need counts towards the
full `pytest -m cuda` total alone, not towards the `pytest -m "cuda and not slow"` set. The table
is checked against the suite: cuda-marked tests it does not know are printed at the end.
"""
from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Callable

# cuda-marked test (pytest node id below tests/) -> marked slow too
TESTS = {
    "test_dynamics_fit.py::test_cuda_matches_cpu": False,
    "test_loop.py::test_whole_loop_runs_on_cuda[fitted]": False,
    "test_loop.py::test_whole_loop_runs_on_cuda[analytic]": False,
    "test_loop.py::test_gpu_kernels_run_the_loop_with_the_default_gpu_metrics": False,
    "test_lqg_dual.py::test_cuda_matches_cpu": False,
    "test_lqg_forward.py::test_warp_kernel_on_cuda_equals_cpu": False,
    "test_lqg_fused.py::test_fused_sweep_cuda_equals_cpu": False,
    "test_lqg_tiles.py::test_block_kernel_cuda_equals_thread_kernel_on_cpu[32]": False,
    "test_lqg_tiles.py::test_block_kernel_cuda_equals_thread_kernel_on_cpu[64]": False,
    "test_lqg_tiles.py::test_block_kernel_cuda_equals_thread_kernel_on_cpu[128]": False,
    "test_physics_cuda.py::test_cuda_matches_cpu[dtype0-planar3]": False,
    "test_physics_cuda.py::test_cuda_matches_cpu[dtype0-arm7]": True,
    "test_physics_cuda.py::test_cuda_matches_cpu[dtype1-planar3]": False,
    "test_physics_cuda.py::test_cuda_matches_cpu[dtype1-arm7]": True,
    "test_policy.py::test_cuda_policy_pipeline": False,
    "test_policy_graphed.py::test_graphed_loop_on_cuda_is_the_packed_loop[300-50-False]": False,
    "test_policy_graphed.py::test_graphed_loop_on_cuda_is_the_packed_loop[130-50-False]": False,
    "test_policy_graphed.py::test_graphed_loop_on_cuda_is_the_packed_loop[100-25-True]": False,
    "test_policy_graphed.py::test_graphed_stacked_loop_on_cuda_is_the_eager_stacked_loop": False,
    "test_robots.py::test_fk_on_cuda_matches_cpu": False,
    "test_rollout_kernels.py::test_rollout_kernels_on_cuda_equal_cpu[planar3]": False,
    "test_rollout_kernels.py::test_rollout_kernels_on_cuda_equal_cpu[arm7]": False,
}
# (test_dynamics_fit, test_policy, test_policy_graphed and test_robots run torch alone on the GPU: no Warp module)


@dataclass(frozen=True)
class Entry:
    build: Callable  # () -> warp Module, as the tests build it
    tests: tuple[str, ...]  # short names: file stem without "test_", then the test's parameters


def _physics(n: int, f64: bool, lin: bool):
    def build():
        import warp as wp
        from physics import _kernels

        k = _kernels.build(n, wp.float64 if f64 else wp.float32)
        return (k.linearize_kernel if lin else k.step_kernel).module
    return build


def _task(robot: str):
    from dgps.config import compose
    from dgps.task.reaching import ReachingTask
    from robots import load_robot

    r = load_robot(robot)
    task = ReachingTask.from_config(compose([f"task={robot}"]).task, r)
    return r.n_joints, task


def _rollout(robot: str, hidden: tuple | None = None):
    """The rollout module of `robot`'s task (float64, the task's features), or with `hidden` the
    ReLU-network rollout of widths (dX, *hidden, n)."""
    def build():
        import warp as wp
        from dgps.task import rollout_kernels as rk

        n, task = _task(robot)
        args = (n, wp.float64, task.planar)
        extra = (task.yaw_line, task.rotation == "matrix")
        if hidden is None:
            return rk.build(*args, *extra).features_kernel.module
        return rk.build_mlp(*args, (task.dX, *hidden, n), *extra).mlp_rollout_kernel.module
    return build


def _sweep(dX: int, dU: int, n_refs: int):
    def build():
        from dgps.lqg import _sweep_kernels

        return _sweep_kernels.build(dX, dU, n_refs).module
    return build


def _tiles(dX: int, dU: int, n_refs: int, block_dim: int):
    def build():
        from dgps.lqg import _sweep_tiles

        return _sweep_tiles.build(dX, dU, n_refs, block_dim).module
    return build


def _cost(dX: int, dU: int):
    def build():
        from dgps.lqg import _cost_kernels

        return _cost_kernels.build(dX, dU).module
    return build


LOOP = ("loop[fitted]", "loop[analytic]", "loop")  # "loop": the GPU kernels' run (fitted dynamics)
PHYS = {(n, f64): f"physics_cuda[{'dtype0' if f64 else 'dtype1'}-{'planar3' if n == 3 else 'arm7'}]"
        for n in (3, 7) for f64 in (True, False)}
ENTRIES = [
    Entry(_physics(3, True, False), LOOP + (PHYS[3, True],)),
    Entry(_physics(3, True, True), ("loop[analytic]", PHYS[3, True])),
    Entry(_physics(3, False, False), (PHYS[3, False],)),
    Entry(_physics(3, False, True), (PHYS[3, False],)),
    Entry(_physics(7, True, False), (PHYS[7, True],)),
    Entry(_physics(7, True, True), (PHYS[7, True],)),
    Entry(_physics(7, False, False), (PHYS[7, False],)),
    Entry(_physics(7, False, True), (PHYS[7, False],)),
    Entry(_rollout("planar3"), LOOP + ("rollout_kernels[planar3]",)),
    Entry(_rollout("planar3", (40, 40)), LOOP + ("rollout_kernels[planar3]",)),
    Entry(_rollout("arm7"), ("rollout_kernels[arm7]",)),
    Entry(_rollout("arm7", (40, 40)), ("rollout_kernels[arm7]",)),
    Entry(_sweep(12, 3, 1), LOOP),
    Entry(_sweep(12, 3, 3), LOOP),
    Entry(_cost(12, 3), LOOP),
    Entry(_sweep(4, 2, 3), ("lqg_dual",)),
    Entry(_cost(5, 2), ("lqg_forward",)),
    Entry(_sweep(5, 2, 3), ("lqg_fused",)),
    Entry(_tiles(12, 3, 1, 64), ("loop",)),
    Entry(_tiles(12, 3, 3, 64), ("loop", "lqg_tiles[64]")),
    Entry(_tiles(12, 3, 3, 32), ("lqg_tiles[32]",)),
    Entry(_tiles(12, 3, 3, 128), ("lqg_tiles[128]",)),
]


def _short(node: str) -> str:
    f, _, t = node.partition("::")
    return f.removeprefix("test_").removesuffix(".py") + (t[t.index("["):] if "[" in t else "")


def _slow(short: str) -> bool:
    return any(_short(k) == short and v for k, v in TESTS.items())


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


_COLLECT = """
import sys, pytest
class P:
    def pytest_collection_finish(self, session):
        for it in session.items:
            print("@@", it.nodeid, int(it.get_closest_marker("slow") is not None))
sys.exit(pytest.main(["--co", "-q", "-p", "no:cacheprovider", "-m", "cuda", "tests"], plugins=[P()]))
"""


def collected() -> dict[str, bool] | None:
    """`pytest --co -m cuda`: node id (below tests/) -> marked slow, or None when collection fails."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    try:
        out = subprocess.run([sys.executable, "-c", _COLLECT], cwd=root, capture_output=True, text=True,
                             timeout=300).stdout
    except (OSError, subprocess.TimeoutExpired):
        return None
    got = {}
    for line in out.splitlines():
        if line.startswith("@@ tests/"):
            node, slow = line[3:].rsplit(" ", 1)
            got[node.removeprefix("tests/")] = slow == "1"
    return got or None


def table_problems(got: dict[str, bool]) -> list[tuple[str, list[str]]]:
    """Where TESTS and ENTRIES disagree with the collected cuda tests (empty: they agree)."""
    short = {_short(k) for k in TESTS}
    used = {t for e in ENTRIES for t in e.tests}
    return [(what, sorted(ids)) for what, ids in [
        ("collected but not in this table", set(got) - set(TESTS)),
        ("in this table but not collected", set(TESTS) - set(got)),
        ("marked slow differently from this table", {k for k in set(got) & set(TESTS) if got[k] != TESTS[k]}),
        ("named by a module but not a cuda test", used - short)] if ids]


def _compile(module, arch: int | None, cubin: bool) -> float:
    """Seconds to compile `module` into a fresh folder: for sm_`arch` by NVRTC, or with arch
    None for the CPU by Warp's clang."""
    import warp as wp

    with tempfile.TemporaryDirectory() as out:
        t = time.perf_counter()
        if arch is None:
            wp.compile_aot_module(module, device="cpu", module_dir=out)
        else:
            wp.compile_aot_module(module, arch=arch, module_dir=out, use_ptx=not cubin)
        return time.perf_counter() - t


def _warm_up(arch: int | None, cubin: bool) -> float:
    """The compiler's start-up and its precompiled header, on a one-kernel module (once per
    process, on the GPU machine as here)."""
    import warp as wp

    @wp.kernel(module=wp.get_module("bench_cuda_compile_warm_up"))
    def warm_up(a: wp.array(dtype=float)):
        a[wp.tid()] = 1.0

    return _compile(warm_up.module, arch, cubin)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.cuda_compile", description=__doc__.split("\n\n")[0])
    ap.add_argument("--arch", type=int, default=90, help="CUDA architecture (90: H100)")
    ap.add_argument("--cubin", action="store_true", help="compile to CUBIN (NVRTC + ptxas) instead of PTX")
    ap.add_argument("--cpu", action="store_true", help="time the CPU (clang) compiles of the same modules instead")
    ap.add_argument("--fast", action="store_true", help='only the modules of pytest -m "cuda and not slow"')
    ap.add_argument("--only", default=None, help="comma-separated substrings of module names")
    ap.add_argument("--no-check", action="store_true", help="skip the check of the table against pytest --co")
    args = ap.parse_args(argv)

    import warp as wp
    from warp._src import context

    import warnings

    warnings.filterwarnings("ignore", message="compile_aot_module: CPU module is being compiled with -march=native")
    wp.config.quiet = True
    wp.init()
    if not args.cpu and args.arch not in (context.runtime.nvrtc_supported_archs or ()):
        print(f"this warp-lang build has no NVRTC for sm_{args.arch}")
        return 1
    tk = context.runtime.toolkit_version
    arch = None if args.cpu else args.arch
    target = "Warp's clang for this CPU" if args.cpu else f"NVRTC to sm_{args.arch} {'CUBIN' if args.cubin else 'PTX'}"
    print(f"Warp module compiles of `pytest -m cuda`, {target} (a prediction: no GPU)")
    print(f"machine: {_cpu_model()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}; "
          f"warp {wp.__version__}, NVRTC (CUDA toolkit) {'.'.join(map(str, tk)) if tk else '?'}; "
          f"python {platform.python_version()}")
    print("one module at a time; 'slow' marks a module only `-m \"cuda and slow\"` tests need\n")
    rows = []
    warm = _warm_up(arch, args.cubin)
    width = 58
    print(f"{'module':<{width}} {'s':>7}  tests")
    print(f"{'(compiler start-up, precompiled header)':<{width}} {warm:7.1f}")
    for e in ENTRIES:
        mod = e.build()
        slow = all(_slow(t) for t in e.tests)
        if (args.only and not any(s in mod.name for s in args.only.split(","))) or (args.fast and slow):
            continue
        sec = _compile(mod, arch, args.cubin)
        rows.append((mod.name, sec, slow))
        print(f"{mod.name:<{width}} {sec:7.1f}  {', '.join(e.tests)}{'  (slow)' if slow else ''}", flush=True)
    full = warm + sum(s for _, s, _ in rows)
    fast = warm + sum(s for _, s, slow in rows if not slow)
    totals = [('total, pytest -m "cuda and not slow"', fast)] + ([] if args.fast else [("total, pytest -m cuda", full)])
    if args.only:
        totals = [("total of these modules", full)]
    print()
    for label, sec in totals:
        print(f"{label:<{width}} {sec:7.1f}  ({sec / 60:.1f} min)")
    if not args.no_check:
        got = collected()
        if got is None:
            print("\n(could not collect the cuda tests to check the table)")
        else:
            problems = table_problems(got)
            for what, ids in problems:
                print(f"\ncuda tests {what}:\n  " + "\n  ".join(ids))
            if not problems:
                print(f"\n(the table's {len(TESTS)} cuda tests, {sum(TESTS.values())} of them slow, are those "
                      "pytest --co -m cuda collects)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
