"""Per-source-line profile of a Warp CPU kernel: where inside the kernel the time goes.

    python -m bench.warp_line_profile lqg-sweep [--reps 30] [--top 25]
    python -m bench.warp_line_profile tvlg-rollout
    python -m bench.warp_line_profile linearize [--robot arm7]

pyinstrument and cProfile see a kernel launch as one opaque call, and `perf` alone sees the
JIT-loaded kernel as anonymous addresses. This script runs the workload under `perf record`
with the kernel's module compiled with line tables (`-debug-info-kind=line-tables-only`: the
code is otherwise the same as the default build), maps each sample's address to the generated
C++ line (addr2line on the cached object file) and that to the Python line it came from (the
`<L n>` comments Warp writes), and prints the share of the kernel's samples per Python line.
Samples in libc's memcpy / memset (large matrix temporaries that the compiler copies out of
line) are counted separately: their callers are not resolved.

Needs `perf` and `addr2line` (binutils) on the PATH and a kernel launched on the CPU. The
workloads:
- lqg-sweep: the fused LQG sweep (`dgps.lqg._sweep_kernels`) on the planted problem of
  bench/lqg (64 candidates per launch, one thread);
- tvlg-rollout: planar3's fused linear-Gaussian rollout (`dgps.task.rollout_kernels`), 24 rollouts
  of 500 steps;
- linearize: the forward-mode step Jacobian (`ArmDynamics.linearize`, `_kernels.linearize_kernel`)
  of planar3 (or --robot) at 1024 states.
"""
from __future__ import annotations

import argparse
import collections
import glob
import os
import re
import shutil
import subprocess
import sys
import tempfile

LINE_FLAGS = "-debug-info-kind=line-tables-only -dwarf-version=4"


def _workload_lqg_sweep():
    import torch
    import warp as wp

    import dgps.lqg.dual as dual
    from bench.lqg import make_problem
    from dgps.lqg import fused

    torch.set_num_threads(1)
    fused.set_cpu_threads(1)  # the launch on this thread, so that one kernel shows
    prob, eps, chi, xi = make_problem(4, "cpu")
    p = dual._Problem(*prob, eps, chi, xi, backend="warp")
    kern = p.sweep.fused.k.sweep
    _with_line_tables(wp, kern.module)
    eta = torch.logspace(-1, 1.5, 16, dtype=torch.float64).expand(4, 16).contiguous()
    omega, nu = torch.full_like(eta, 0.05), torch.full_like(eta, 0.5)
    run = lambda: p.evaluate(eta, omega, nu, want_policy=False)  # noqa: E731
    return kern, run


def _workload_tvlg_rollout():
    import torch
    import warp as wp

    from dgps.task.rollout_kernels import build
    from dgps.task.rollout_kernels import simulate_linear_gaussian
    from dgps.task.sampling import linear_gaussian_offset
    from dgps.config import compose
    from dgps.task.reaching import ReachingTask
    from physics import ArmDynamics
    from robots import load_robot

    sim = ArmDynamics(load_robot("planar3"))
    task = ReachingTask.from_config(compose(["task=planar3"]).task, sim.robot).with_fk(sim.ee_pose, "cpu")
    B, T = 24, 500
    tgt, obs = task.condition_frames(torch.arange(B) % len(task.conditions), torch.float64, "cpu")
    g = torch.Generator().manual_seed(0)
    q0 = 0.4 * torch.randn(B, sim.n, generator=g, dtype=torch.float64)
    qd0 = torch.zeros_like(q0)
    K = 0.1 * torch.randn(B, T, sim.n, task.dX, generator=g, dtype=torch.float64)
    k = torch.randn(B, T, sim.n, generator=g, dtype=torch.float64)
    chol = 0.3 * torch.eye(sim.n, dtype=torch.float64).expand(B, T, sim.n, sim.n)
    noise = torch.randn(B, T, sim.n, generator=g, dtype=torch.float64)
    offset = linear_gaussian_offset(k, chol, noise)
    frames = task.feature_frames(tgt, obs)
    kern = build(sim.n, sim.warp_scalar, True).tvlg_rollout_kernel
    _with_line_tables(wp, kern.module)
    run = lambda: simulate_linear_gaussian(sim, frames, q0, qd0, K, offset)  # noqa: E731
    return kern, run


def _workload_linearize():
    import warp as wp

    from physics import ArmDynamics
    from tests.physics_problems import interior_states
    from robots import load_robot

    robot = load_robot(os.environ.get("WLP_ROBOT", "planar3"))
    sim = ArmDynamics(robot)
    q, qd, tau = interior_states(robot, 1024, seed=0, torque_fraction=0.5)
    kern = sim.kernels.linearize_kernel
    _with_line_tables(wp, kern.module)
    run = lambda: sim.linearize(q, qd, tau, method="forward")  # noqa: E731
    return kern, run


WORKLOADS = {"lqg-sweep": _workload_lqg_sweep, "tvlg-rollout": _workload_tvlg_rollout,
             "linearize": _workload_linearize}


def _with_line_tables(wp, module) -> None:
    flags = module.options.get("cpu_compiler_flags") or wp.config.cpu_compiler_flags or ""
    wp.set_module_options({"cpu_compiler_flags": f"{flags} {LINE_FLAGS}".strip()}, module=module)


def _child(name: str, reps: int, info_path: str) -> int:
    """Inside `perf record`: warm up, write the kernel's load address and files, run reps."""
    import ctypes

    kern, run = WORKLOADS[name]()
    run()  # compile (cached per flags) and load
    found = [(ex, key, h) for ex in kern.module.execs.values() if ex.device.is_cpu
             for key, h in ex.kernel_hooks.items() if kern.func.__name__ in key]
    if not found:
        raise RuntimeError(f"{name}: kernel {kern.key} not loaded on the CPU")
    ex, key, h = found[0]
    obj = ex.binary_path  # the object file this process loaded; Warp writes the .cpp beside it
    cpp = glob.glob(os.path.join(os.path.dirname(obj), "*.cpp"))[0]
    with open(info_path, "w") as f:
        addr = ctypes.cast(h.forward, ctypes.c_void_p).value
        kfile = os.path.basename(kern.func.__code__.co_filename)
        f.write(f"{addr}\n{key}_cpu_forward\n{cpp}\n{obj}\n{kfile}\n")
    for _ in range(reps):
        run()
    return 0


def _python_line(src: list[str], n: int, kernel_file: str = "?") -> tuple[str | None, str]:
    """("file.py:line", text) of the Python statement that generated C++ line n (1-based): the
    nearest `<L line>` comment above it. The file is that of the enclosing function: Warp writes
    a `// path.py:first_line` header above each wp.func, none above the kernel itself (whose
    file is `kernel_file`)."""
    for k in range(n - 1, max(-1, n - 400), -1):
        m = re.search(r"//(.*)<L (\d+)>", src[k])
        if m:
            return f"{_enclosing_file(src, k, kernel_file)}:{m.group(2)}", m.group(1).strip()
    return None, "(no Python line)"


def _enclosing_file(src: list[str], k: int, kernel_file: str) -> str:
    for j in range(k, -1, -1):
        if re.match(r"^(static |void |WP_API )", src[j]):  # the enclosing function's first line
            h = re.match(r"^// (\S+\.py):\d+$", src[j - 1]) if j else None
            return os.path.basename(h.group(1)) if h else kernel_file
    return kernel_file


def report(perf_data: str, info_path: str, top: int) -> None:
    base_s, sym, cpp, obj, kfile = open(info_path).read().split("\n")[:5]
    base = int(base_s)
    nm = subprocess.run(["nm", "-S", obj], capture_output=True, text=True, check=True).stdout
    rows = [line.split() for line in nm.splitlines()]
    row = next(r for r in rows if r[-1] == sym)
    fstart = int(row[0], 16)
    # the whole text of the object (the kernel's own wp.funcs are separate functions when the
    # compiler does not inline them): assumes the loader keeps the section's layout
    text = [(int(r[0], 16), int(r[1], 16)) for r in rows if len(r) == 4 and r[2] in "tT"]
    lo_off = min(a for a, _ in text)
    hi_off = max(a + n for a, n in text)
    base -= fstart  # load address of offset 0
    script = subprocess.run(["perf", "script", "-i", perf_data, "-F", "ip,sym"],
                            capture_output=True, text=True).stdout.splitlines()
    counts, copies, total = collections.Counter(), 0, 0
    for line in script:
        parts = line.split()
        if not parts:
            continue
        total += 1
        ip = int(parts[0], 16)
        if base + lo_off <= ip < base + hi_off:
            counts[ip - base] += 1
        elif len(parts) > 1 and re.match(r"__mem(move|cpy|set)", parts[1]):
            copies += 1
    inside = sum(counts.values())
    if not inside:
        print("no samples inside the kernel (was it launched on the CPU?)")
        return
    addrs = sorted(counts)
    out = subprocess.run(["addr2line", "-i", "-a", "-e", obj] + [hex(a) for a in addrs],
                         capture_output=True, text=True, check=True).stdout.splitlines()
    frames, cur = {}, None
    for line in out:
        if line.startswith("0x"):
            cur = int(line, 16)
            frames[cur] = []
        elif cur is not None:
            frames[cur].append(line)
    src = open(cpp).read().splitlines()
    base_name = os.path.basename(cpp)
    per_line = collections.Counter()
    for a in addrs:
        own = [f for f in frames.get(a, []) if base_name in f]
        num = own[0].rsplit(":", 1)[1].split()[0] if own else ""
        key = _python_line(src, int(num), kfile) if num.isdigit() else (None, "(no line info)")
        per_line[key] += counts[a]
    print(f"# {sym}: {inside} samples in the kernel, {copies} in libc memcpy/memset "
          f"(callers not resolved: the kernel's out-of-line matrix copies and torch's), "
          f"{total} in the process")
    print(f"{'share':>6s}  {'where':24s}  Python statement")
    for (where, text), c in per_line.most_common(top):
        print(f"{c / inside:6.1%}  {where or '?':24s}  {text[:90]}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.warp_line_profile", description=__doc__.split("\n")[0])
    ap.add_argument("workload", choices=sorted(WORKLOADS))
    ap.add_argument("--reps", type=int, default=30)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--freq", type=int, default=2000, help="perf sampling frequency [Hz]")
    ap.add_argument("--robot", default=None, help="linearize: the robot (default planar3)")
    ap.add_argument("--child-info", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.robot:
        os.environ["WLP_ROBOT"] = a.robot  # read by the child
    if a.child_info:
        return _child(a.workload, a.reps, a.child_info)
    for tool in ("perf", "addr2line", "nm"):
        if shutil.which(tool) is None:
            print(f"{tool}: not found on the PATH (install linux-tools / binutils)")
            return 2
    with tempfile.TemporaryDirectory() as tmp:
        info, data = os.path.join(tmp, "info"), os.path.join(tmp, "perf.data")
        cmd = ["perf", "record", "-q", "-F", str(a.freq), "-o", data, sys.executable, "-m",
               "bench.warp_line_profile", a.workload, "--reps", str(a.reps), "--child-info", info]
        r = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        if r.returncode != 0 or not os.path.exists(info):
            print(r.stderr[-3000:])
            return r.returncode or 1
        report(data, info, a.top)
    return 0


if __name__ == "__main__":
    sys.exit(main())
