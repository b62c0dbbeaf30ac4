"""Rerun recordings of a run: every sample's arm on a `sim_time` timeline, per `iteration`.

Entities (all under `world/` unless noted):
- `world/cond_{i}/target`, `world/cond_{i}/obstacle`: static scene geometry per condition;
- `world/cond_{i}/sample_{j}/arm`: the arm as a line strip (base, joints, end effector) over sim_time;
- `world/cond_{i}/sample_{j}/ee_trace`: the end-effector path of that sample, one strip per iteration;
- `world/cond_{i}/policy/...`: the same for the global policy's noise-free rollout;
- `metrics/<name>`: scalars on the `iteration` timeline.
Good samples are green, bad samples red, the others grey, the global policy blue.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

GREY = (160, 160, 160, 140)
GOOD = (40, 200, 60, 255)
BAD = (230, 40, 40, 255)
POLICY = (40, 110, 240, 255)
TARGET = (40, 200, 60, 255)
OBSTACLE = (220, 50, 50, 160)


class RolloutRecorder:
    """Writes `rollouts.rrd`; a no-op when disabled, so the loop never branches on it."""

    def __init__(self, path: str | Path | None, run_name: str = "dgps", spawn: bool = False, time_stride: int = 5):
        self.enabled = path is not None or spawn
        self.time_stride = max(1, int(time_stride))
        if not self.enabled:
            self.rec = None
            return
        import rerun as rr

        self.rr = rr
        self.rec = rr.RecordingStream("dgps", recording_id=run_name)
        if spawn:
            # start a viewer without connecting, then stream to it and to the file at once
            self.rec.spawn(connect=False)
            sinks = [rr.GrpcSink()] + ([rr.FileSink(str(path))] if path is not None else [])
            self.rec.set_sinks(*sinks)
        else:
            self.rec.save(str(path))

    def log_scene(self, targets: np.ndarray, obstacles: np.ndarray, obstacle_radius: float, obstacle_height: float,
                  names: list[str]) -> None:
        """targets [C, 3] positions, obstacles [C, 3] centres (vertical cylinders); static entities."""
        if not self.enabled:
            return
        rr = self.rr
        for c, name in enumerate(names):
            self.rec.log(f"world/{name}/target", rr.Points3D([targets[c]], radii=[0.015], colors=[TARGET]), static=True)
            self.rec.log(
                f"world/{name}/obstacle",
                rr.Cylinders3D(lengths=[obstacle_height], radii=[obstacle_radius], centers=[obstacles[c]], colors=[OBSTACLE]),
                static=True,
            )

    def log_rollouts(self, iteration: int, names: list[str], arm_points: np.ndarray, dt: float,
                     good: np.ndarray | None = None, bad: np.ndarray | None = None, label: str = "sample") -> None:
        """arm_points [C, N, T+1, P, 3]: polyline of the arm (base .. end effector) per time step.

        Sends whole time columns per sample (one call per sample, not per step).
        """
        if not self.enabled:
            return
        rr = self.rr
        C, N, T1 = arm_points.shape[:3]
        steps = np.arange(0, T1, self.time_stride)
        times = steps * dt
        for c in range(C):
            for j in range(N):
                if label == "policy":
                    color, path = POLICY, f"world/{names[c]}/policy"
                else:
                    color = GOOD if good is not None and j in good[c] else BAD if bad is not None and j in bad[c] else GREY
                    path = f"world/{names[c]}/{label}_{j}"
                pts = arm_points[c, j]
                self.rec.send_columns(
                    f"{path}/arm",
                    indexes=[rr.TimeColumn("iteration", sequence=np.full(len(steps), iteration)),
                             rr.TimeColumn("sim_time", duration=times)],
                    columns=rr.LineStrips3D.columns(strips=[pts[s] for s in steps], colors=[color] * len(steps)),
                )
                self.rec.set_time("iteration", sequence=iteration)
                self.rec.log(f"{path}/ee_trace", rr.LineStrips3D([pts[:, -1]], colors=[color], radii=[0.003]))
        self.rec.reset_time()

    def log_metrics(self, iteration: int, metrics: dict[str, float]) -> None:
        if not self.enabled:
            return
        self.rec.set_time("iteration", sequence=iteration)
        for k, v in metrics.items():
            if isinstance(v, (int, float, np.floating, np.integer)) and np.isfinite(v):
                self.rec.log(f"metrics/{k}", self.rr.Scalars(float(v)))
        self.rec.reset_time()

    def close(self) -> None:
        if self.rec is not None:
            self.rec.flush()
            self.rec = None
            self.enabled = False


def read_summary(path: str | Path) -> dict[str, list[str]]:
    """Entity path -> timelines of a recording, read back with rerun's chunk reader (for tests and tools)."""
    from rerun.chunk import RrdReader

    out: dict[str, list[str]] = {}
    for line in RrdReader(str(path)).store().summary().splitlines():
        line = line.strip()
        if not line.startswith("/"):
            continue
        entity = line.split(" ", 1)[0]
        tl = line.split("timelines=", 1)[1].split("]", 1)[0].strip("[")
        out[entity] = [s.strip().strip("'") for s in tl.split(",") if s.strip()]
    return out
