"""Demo: joint-space PD control of planar3 and arm7 in the Warp simulator.

`python -m physics.demo [--device cpu] [--seconds 6] [--out runs/demo]` simulates each arm from its
initial joints to a target under tau = Kp (q* - q) + g(q), Kp = diag(torque limit) per rad and g
from `ArmDynamics.bias` (the torques are clipped by the simulator), prints final joint error,
energy and simulation speed, and writes a PNG of the end-effector path.
The derivative action is the joints' own damping (integrated implicitly, so always stable): an
explicit derivative gain sampled at the 0.03 s control step limit-cycles on the light distal links.
"""
from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch

from physics import ArmDynamics
from robots import load_robot

F64 = torch.float64
# planar3 starts at the paper's (-90, 20, 2) degrees; arm7 from a hanging pose; targets in range
SCENES = {
    "planar3": ([-90.0, 20.0, 2.0], [-20.0, 60.0, 30.0]),
    "arm7": ([0.0, 0.0, 0.0, 20.0, 0.0, 0.0, 0.0], [40.0, 30.0, 20.0, 70.0, 20.0, 20.0, 10.0]),
}


def simulate(name: str, seconds: float, device: str):
    robot = load_robot(name)
    dyn = ArmDynamics(robot, dt=0.03, substeps=30, device=device)
    q0_deg, target_deg = SCENES[name]
    q0 = torch.tensor([q0_deg], dtype=F64, device=device) * math.pi / 180
    target = torch.tensor([target_deg], dtype=F64, device=device) * math.pi / 180
    kp = dyn.torque_limit  # N m per rad

    def pd(t, q, qd):
        return kp * (target - q) + dyn.bias(q, torch.zeros_like(q))

    T = int(round(seconds / dyn.dt))
    dyn.rollout(q0, torch.zeros_like(q0), pd, horizon=2)  # compile / warm up outside the timing
    t0 = time.perf_counter()
    q, qd = dyn.rollout(q0, torch.zeros_like(q0), pd, horizon=T)
    wall = time.perf_counter() - t0
    ee = dyn.ee_pose(q[0])[:, :3, 3].cpu().numpy()
    energy = dyn.energy(q[0], qd[0]).cpu().numpy()
    err = (q[0, -1] - target[0]).abs().max().item()
    return dict(name=name, T=T, err_deg=err * 180 / math.pi, e0=energy[0], e1=energy[-1], steps_s=T / wall, ee=ee)


def plot(results, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 4.5))
    for ax, r in zip(np.atleast_1d(axes), results):
        ee = r["ee"]
        ax.plot(ee[:, 0], ee[:, 1], "-", lw=1.5)
        ax.plot(ee[0, 0], ee[0, 1], "go", label="start")
        ax.plot(ee[-1, 0], ee[-1, 1], "rx", label="end")
        ax.set_title(f"{r['name']}: end-effector path (x-y)")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.axis("equal")
        ax.legend()
    out.mkdir(parents=True, exist_ok=True)
    path = out / "ee_path.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m physics.demo", description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--seconds", type=float, default=6.0)
    p.add_argument("--out", type=Path, default=Path("runs/demo"))
    a = p.parse_args(argv)
    import warp as wp

    wp.config.log_level = wp.LOG_WARNING  # no Warp init/module-load lines in the table
    results = [simulate(name, a.seconds, a.device) for name in SCENES]
    print(f"{'robot':<8} {'steps':>6} {'final |q - q*| [deg]':>21} {'E start [J]':>12} {'E end [J]':>10} {'steps/s':>9}")
    for r in results:
        print(f"{r['name']:<8} {r['T']:>6} {r['err_deg']:>21.3f} {r['e0']:>12.4f} {r['e1']:>10.4f} {r['steps_s']:>9.0f}")
    print(f"wrote {plot(results, a.out)}")


if __name__ == "__main__":
    main()
