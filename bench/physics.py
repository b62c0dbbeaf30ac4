"""Benchmark of `physics.ArmDynamics`: rollout throughput and linearization cost.

`python -m bench.physics [--device cpu] [--batch 24,1024] [--horizon 500] [--repeats 3]` prints, for
planar3 and arm7 (dt = 0.03 s, 30 substeps, float64):
- rollout throughput: control steps per second (B * T / wall time) of one `rollout` with a torque
  tensor [B, T, n] (a single Warp launch);
- linearization time per state: `linearize(method="forward")` (forward-mode tangents through the
  30 substeps in one launch, the default) and `linearize(method="tape")` (Warp autodiff over the
  30 recorded substeps, 2n backward passes for the whole batch) against central finite
  differences of the same `step` (all 2 * 3n perturbed states of the batch in ONE batched `step`
  call, i.e. the fastest FD), the ratios FD / forward and FD / autodiff, the largest relative
  difference of forward and tape (exact against exact) and of forward and FD (a sanity check).
Every number is the median of --repeats timed runs after an untimed warm-up (kernel compile); the
three linearizations alternate within each repeat, so a change of load hits them alike.
"""
from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time

import torch

from dgps.dynamics.central_differences import step_jacobians

F64 = torch.float64


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip() + f" (Warp CPU backend: one thread; {torch.get_num_threads()} torch threads)"
    except OSError:
        pass
    return platform.processor() or "cpu"


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device, repeats: int, warmup=None) -> float:
    (warmup or fn)()  # untimed: kernel compile, workspaces
    _sync(device)
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        walls.append(time.perf_counter() - t0)
    return statistics.median(walls)


def timed_side_by_side(fns, device, repeats: int) -> list[float]:
    """Median wall time of each fn, the fns alternated within every repeat (so that a change of
    the machine's load hits all of them alike), after an untimed warm-up of each."""
    for fn in fns:
        fn()
    _sync(device)
    walls = [[] for _ in fns]
    for _ in range(repeats):
        for w, fn in zip(walls, fns):
            t0 = time.perf_counter()
            fn()
            _sync(device)
            w.append(time.perf_counter() - t0)
    return [statistics.median(w) for w in walls]


def states(robot, B: int, device, seed: int = 0):
    from tests.physics_problems import interior_states

    q, qd, tau = interior_states(robot, B, seed, torque_fraction=0.5)
    return q.to(device), qd.to(device), tau.to(device)


def fd_linearize(dyn, q, qd, tau, eps: float = 1e-6):
    """Central differences of `step`, all 2 * (2n + n) perturbations in one batched call."""
    return step_jacobians(dyn.step, q, qd, tau, eps)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.physics", description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--batch", default="24,1024", help="comma-separated batch sizes")
    ap.add_argument("--horizon", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--robots", default="planar3,arm7")
    args, _ = ap.parse_known_args(argv)

    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # keep the table clean of Warp's init/module-load lines
    from physics import ArmDynamics
    from robots import load_robot

    device = torch.device(args.device)
    batches = [int(b) for b in args.batch.split(",")]
    print(f"device: {device_name(device)}; dt 0.03 s, 30 substeps, float64, T = {args.horizon}, "
          f"median of {args.repeats}")
    roll_rows, lin_rows = [], []
    for name in args.robots.split(","):
        robot = load_robot(name)
        dyn = ArmDynamics(robot, dt=0.03, substeps=30, device=device, dtype=F64)
        n = robot.n_joints
        for B in batches:
            q, qd, tau = states(robot, B, device)
            torques = tau[:, None].expand(B, args.horizon, n).contiguous()
            wall = timed(lambda: dyn.rollout(q, qd, torques), device, args.repeats,
                         warmup=lambda: dyn.rollout(q, qd, torques[:, :2]))
            roll_rows.append((name, B, args.horizon, wall, B * args.horizon / wall))
            t_fw, t_ad, t_fd = timed_side_by_side(
                [lambda: dyn.linearize(q, qd, tau, method="forward"), lambda: dyn.linearize(q, qd, tau, method="tape"),
                 lambda: fd_linearize(dyn, q, qd, tau)], device, args.repeats)
            A, Bm = dyn.linearize(q, qd, tau, method="forward")
            A_ad, B_ad = dyn.linearize(q, qd, tau, method="tape")
            A_fd, B_fd = fd_linearize(dyn, q, qd, tau)
            J, J_ad, J_fd = torch.cat([A, Bm], 2), torch.cat([A_ad, B_ad], 2), torch.cat([A_fd, B_fd], 2)

            def rel_diff(X, ref):
                return ((X - ref).flatten(1).abs().amax(1) / ref.flatten(1).abs().amax(1)).max().item()

            rel_ad, rel_fd = rel_diff(J, J_ad), rel_diff(J, J_fd)
            lin_rows.append((name, B, 1e3 * t_fw / B, 1e3 * t_ad / B, 1e3 * t_fd / B, t_fd / t_fw, t_fd / t_ad,
                             rel_ad, rel_fd))
            # each row as soon as it is measured: a run stopped at a large B keeps the rest
            print(f"  {name} B={B}: rollout {wall:.3f} s ({B * args.horizon / wall:,.0f} steps/s); "
                  f"linearize forward {1e3 * t_fw / B:.4f} ms, autodiff {1e3 * t_ad / B:.4f} ms, "
                  f"FD {1e3 * t_fd / B:.4f} ms per state, max rel diff vs tape {rel_ad:.1e}, vs FD {rel_fd:.1e}",
                  flush=True)

    print("\nrollout throughput")
    print(f"{'robot':<8} {'B':>6} {'T':>5} {'wall [s]':>10} {'control steps/s':>16}")
    for name, B, T, wall, sps in roll_rows:
        print(f"{name:<8} {B:>6} {T:>5} {wall:>10.3f} {sps:>16,.0f}")
    print("\nlinearization time per state (one control step, A [2n, 2n] and B [2n, n])")
    print(f"{'robot':<8} {'B':>6} {'forward [ms]':>13} {'autodiff [ms]':>14} {'central FD [ms]':>16} "
          f"{'FD / forward':>13} {'FD / autodiff':>14} {'rel diff tape':>14} {'rel diff FD':>12}")
    for name, B, fw, ad, fd, r_fw, r_ad, rel_ad, rel_fd in lin_rows:
        print(f"{name:<8} {B:>6} {fw:>13.4f} {ad:>14.4f} {fd:>16.4f} {r_fw:>13.2f} {r_ad:>14.2f} "
              f"{rel_ad:>14.1e} {rel_fd:>12.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
