"""Rerun recordings of a run: every sample's arm on a `sim_time` timeline, per `iteration`.

Entities (all under `world/` unless noted; `world` is right-handed, z up):
- `world/cond_{i}/target`, `world/cond_{i}/obstacle`: static scene geometry per condition;
- `world/cond_{i}/sample_{j}/arm`: the arm's kinematic skeleton as a line strip (base, joints, end
  effector) over (iteration, sim_time);
- `world/cond_{i}/sample_{j}/links`: the robot's URDF link geometry, its collision cylinders
  (`Cylinders3D`) and capsules (`Capsules3D`), posed by forward kinematics at every recorded step
  (when the recorder has the robot and the joint angles q; see `log_rollouts`);
- `world/cond_{i}/sample_{j}/ee_trace`: the end-effector path of that sample, one strip per iteration;
- `world/cond_{i}/policy/...`: the same for the global policy's noise-free rollout;
- `metrics/<name>`: run-level scalars on the `iteration` timeline; the per-condition ones
  (`<base>_c{i}` in metrics.csv) as one entity `metrics/per_condition/<base>` with one series per
  condition, named `c{i}`.
Good samples are green, bad samples red, the others grey, the global policy blue.

The recording carries a default blueprint (`default_blueprint`): the 3D view of `world`, and time
series of the distance to the target and of the costs, on the `iteration` timeline.

Batching: rows are buffered and sent as whole columns (`send_columns`), one chunk per entity for
every `flush_every` iterations (and at `close`), not one `log` call per step or per iteration; a
live viewer (`spawn`) gets every iteration at once. A run killed without `close` loses at most the
last `flush_every - 1` iterations of its recording (metrics.csv has them).

Reading back: `read_entity`, `read_scalars` and `read_summary` use only what rerun-sdk itself
depends on (its chunk reader and pyarrow). rerun's DataFrame reader
(`rerun.chunk.RrdReader(path).store().reader(index)`) needs the `rerun-sdk[catalog]` extra
(datafusion, pandas), which this project does not install.
"""
from __future__ import annotations

import re
from collections import defaultdict
from pathlib import Path

import numpy as np

GREY = (160, 160, 160, 140)
GOOD = (40, 200, 60, 255)
BAD = (230, 40, 40, 255)
POLICY = (40, 110, 240, 255)
TARGET = (40, 200, 60, 255)
OBSTACLE = (220, 50, 50, 160)

_PER_CONDITION = re.compile(r"^(?P<base>.+)_c(?P<i>\d+)$")
PER_CONDITION_PREFIX = "metrics/per_condition/"

# the metrics the default blueprint plots, when the run logs them
DISTANCE_METRICS = ("final_dist_train", "final_dist_test", "sample_dist_train")
COST_METRICS = ("mean_sample_cost",)
SAFE_COST_METRICS = ("safe_cost_total",)


def default_blueprint():
    """3D view of the arms and scene (left); distance to target, mean sample cost and safe-distance
    cost per iteration (right); the time panel on the `iteration` timeline."""
    import rerun.blueprint as rrb

    def series(name, metrics):
        return rrb.TimeSeriesView(name=name, origin="metrics", contents=[f"metrics/{m}" for m in metrics])

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="arm and scene", origin="world"),
            rrb.Vertical(
                series("distance to target [m]", DISTANCE_METRICS),
                series("mean sample cost", COST_METRICS),
                series("safe-distance cost of the samples", SAFE_COST_METRICS),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="iteration"),
    )


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] -> unit quaternions [..., 4] (x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    lead = R.shape[:-2]
    return Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat().reshape(*lead, 4)


class _Rows:
    """Rows of one entity waiting to be sent: blocks of equally shaped arrays, concatenated on flush."""

    __slots__ = ("kind", "iteration", "sim_time", "fields")

    def __init__(self, kind: str):
        self.kind = kind
        self.iteration: list[np.ndarray] = []
        self.sim_time: list[np.ndarray] | None = []
        self.fields: dict[str, list] = defaultdict(list)

    def add(self, iteration: np.ndarray, sim_time: np.ndarray | None, **fields) -> None:
        self.iteration.append(np.asarray(iteration, dtype=np.int64))
        if sim_time is None:
            self.sim_time = None
        else:
            self.sim_time.append(np.asarray(sim_time, dtype=np.float64))
        for k, v in fields.items():
            self.fields[k].append(v)


class RolloutRecorder:
    """Writes `rollouts.rrd`; a no-op when disabled, so the loop never branches on it.

    robot: a `robots.Robot`; with it (and the joint angles passed to `log_rollouts`) the link
    geometry is recorded, without it only the skeleton lines.
    flush_every: iterations buffered per batch of columns (1 when a viewer is spawned).
    """

    def __init__(self, path: str | Path | None, run_name: str = "dgps", spawn: bool = False, time_stride: int = 5,
                 robot=None, flush_every: int = 10):
        self.enabled = path is not None or spawn
        self.time_stride = max(1, int(time_stride))
        self.robot = robot
        self.flush_every = 1 if spawn else max(1, int(flush_every))
        self._rows: dict[str, _Rows] = {}
        self._pending_iterations: set[int] = set()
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
        self.rec.send_blueprint(default_blueprint(), make_active=True, make_default=True)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # ------------------------------------------------------------------ logging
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

    def log_rollouts(self, iteration: int, names: list[str], arm_points: np.ndarray | None, dt: float,
                     good: np.ndarray | None = None, bad: np.ndarray | None = None, label: str = "sample",
                     q=None) -> None:
        """arm_points [C, N, T+1, P, 3]: polyline of the arm (base .. end effector) per time step;
        q [C, N, T+1, n] (tensor or array): the joint angles, from which the link geometry is posed
        (needs `robot`; arm_points may then be None, they come from the same kinematics).

        Every `time_stride`-th step is recorded, the last one always.
        """
        if not self.enabled:
            return
        if arm_points is None and (q is None or self.robot is None):
            raise ValueError("log_rollouts needs arm_points, or q and a recorder built with the robot")
        self._start(iteration)
        geometry = q is not None and self.robot is not None
        T1 = (q if arm_points is None else arm_points).shape[2]
        steps = np.unique(np.r_[np.arange(0, T1, self.time_stride), T1 - 1])
        times = steps * dt
        shapes = None
        if geometry:
            poses = self._link_poses(q, steps)  # [C, N, S, n + 2, 4, 4], at the recorded steps only
            shapes = self._shape_poses(poses)  # [C, N, S, K, 4, 4]
        if arm_points is None:
            pts = trace = poses[..., :3, 3]  # the end-effector trace then has the recorded steps only
        else:
            trace = np.asarray(arm_points)
            pts = trace[:, :, steps]
        C, N, S = pts.shape[:3]
        it_col = np.full(S, iteration)
        for c in range(C):
            for j in range(N):
                if label == "policy":
                    color, path = POLICY, f"world/{names[c]}/policy"
                else:
                    color = GOOD if good is not None and j in good[c] else BAD if bad is not None and j in bad[c] else GREY
                    path = f"world/{names[c]}/{label}_{j}"
                self._buffer(f"{path}/arm", "strips", it_col, times, strips=pts[c, j].astype(np.float32),
                             colors=np.tile(color, (S, 1)))
                self._buffer(f"{path}/ee_trace", "trace", [iteration], None,
                             strips=trace[c, j, None, :, -1].astype(np.float32),
                             colors=np.array([color]))
                if shapes is not None and shapes.shape[3]:
                    self._buffer(f"{path}/links", "links", it_col, times, poses=shapes[c, j], colors=color)

    def log_metrics(self, iteration: int, metrics: dict[str, float]) -> None:
        """Numeric, finite values on the `iteration` timeline (others are skipped); `<base>_c{i}`
        keys go to `metrics/per_condition/<base>`, one series per condition (NaN where missing)."""
        if not self.enabled:
            return
        self._start(iteration)
        groups: dict[str, dict[int, float]] = defaultdict(dict)
        for k, v in metrics.items():
            if k == "iteration" or not isinstance(v, (int, float, np.floating, np.integer)) or not np.isfinite(v):
                continue
            m = _PER_CONDITION.match(k)
            if m:
                groups[m["base"]][int(m["i"])] = float(v)
            else:
                self._buffer(f"metrics/{k}", "scalars", [iteration], None, values=np.array([[float(v)]]))
        for base, by_cond in groups.items():
            n = max(by_cond) + 1
            vals = np.full((1, n), np.nan)
            for i, v in by_cond.items():
                vals[0, i] = v
            self._buffer(f"{PER_CONDITION_PREFIX}{base}", "scalars", [iteration], None, values=vals)
        # the loop logs an iteration's metrics last: a full batch goes out now, not at the next iteration
        if len(self._pending_iterations) >= self.flush_every:
            self.flush()

    def flush(self) -> None:
        """Sends everything buffered, one column batch (one chunk) per entity."""
        if not self.enabled:
            return
        for entity, rows in self._rows.items():
            self._send(entity, rows)
        self._rows.clear()
        self._pending_iterations.clear()
        self.rec.flush()

    def close(self) -> None:
        if self.rec is not None:
            self.flush()
            self.rec.disconnect()  # closes the file: writes the footer (chunk manifest)
            self.rec = None
            self.enabled = False

    # ------------------------------------------------------------------ internals
    def _start(self, iteration: int) -> None:
        if iteration not in self._pending_iterations and len(self._pending_iterations) >= self.flush_every:
            self.flush()
        self._pending_iterations.add(int(iteration))

    def _buffer(self, entity: str, kind: str, iteration, sim_time, **fields) -> None:
        rows = self._rows.get(entity)
        if rows is None:
            rows = self._rows[entity] = _Rows(kind)
        rows.add(np.asarray(iteration), sim_time, **fields)

    def _link_poses(self, q, steps: np.ndarray) -> np.ndarray:
        import torch  # local: the recorder module itself loads without torch

        qs = torch.as_tensor(q).detach()[:, :, torch.as_tensor(steps, device=torch.as_tensor(q).device)]
        with torch.no_grad():
            return self.robot.link_poses(qs.to("cpu", torch.float64)).numpy()

    def _shape_poses(self, poses: np.ndarray) -> np.ndarray:
        bodies = np.array([b + 1 for b in self.robot.shape_bodies], dtype=np.int64)
        return poses[..., bodies, :, :] @ self.robot.shape_offsets  # [..., K, 4, 4]

    def _send(self, entity: str, rows: _Rows) -> None:
        rr = self.rr
        it = np.concatenate(rows.iteration)
        indexes = [rr.TimeColumn("iteration", sequence=it)]
        if rows.sim_time is not None:
            indexes.append(rr.TimeColumn("sim_time", duration=np.concatenate(rows.sim_time)))
        R = len(it)
        f = rows.fields
        if rows.kind in ("strips", "trace"):
            strips = [s for block in f["strips"] for s in block]  # R strips [P, 3] (P may differ between blocks)
            colors = np.concatenate(f["colors"]).astype(np.uint8)
            columns = [*rr.LineStrips3D.columns(strips=strips, colors=colors)]
            if rows.kind == "trace":
                columns += [*rr.LineStrips3D.columns(radii=np.full(R, 0.003, dtype=np.float32))]
        elif rows.kind == "links":
            columns = self._link_columns(np.concatenate(f["poses"]), f["colors"], [len(p) for p in f["poses"]])
        elif rows.kind == "scalars":
            n = max(v.shape[1] for v in f["values"])
            vals = np.concatenate([np.pad(v, ((0, 0), (0, n - v.shape[1])), constant_values=np.nan)
                                   for v in f["values"]])
            columns = [*rr.Scalars.columns(scalars=vals.ravel()).partition(np.full(R, n))]
            if entity.startswith(PER_CONDITION_PREFIX):
                names = np.array([f"c{i}" for i in range(n)] * R)
                columns += [*rr.SeriesLines.columns(names=names).partition(np.full(R, n))]
        else:  # pragma: no cover - internal kinds only
            raise ValueError(rows.kind)
        self.rec.send_columns(entity, indexes=indexes, columns=columns)

    def _link_columns(self, T: np.ndarray, colors: list, block_rows: list[int]) -> list:
        """T [R, K, 4, 4] shape poses (axis = local z, centred) -> Cylinders3D / Capsules3D columns."""
        rr = self.rr
        R = T.shape[0]
        color_rows = np.concatenate([np.tile(c, (n, 1)) for c, n in zip(colors, block_rows)]).astype(np.uint8)
        shapes = self.robot.collision_shapes
        quat = _quat_xyzw(T[..., :3, :3]).astype(np.float32)
        columns = []
        for kind, arch in (("cylinder", rr.Cylinders3D), ("capsule", rr.Capsules3D)):
            idx = [k for k, s in enumerate(shapes) if s.kind == kind]
            if not idx:
                continue
            K = len(idx)
            length = np.array([shapes[k].length for k in idx], dtype=np.float32)
            radius = np.array([shapes[k].radius for k in idx], dtype=np.float32)
            Tk = T[:, idx]  # [R, K, 4, 4]
            centre = Tk[..., :3, 3]
            if kind == "capsule":  # rerun's capsule starts at its translation and runs along +z
                where = {"translations": (centre - Tk[..., :3, 2] * length[:, None] / 2).reshape(-1, 3)}
            else:
                where = {"centers": centre.reshape(-1, 3)}
            inst = arch.columns(lengths=np.tile(length, R), radii=np.tile(radius, R),
                                quaternions=quat[:, idx].reshape(-1, 4), colors=np.repeat(color_rows, K, axis=0),
                                **where).partition(np.full(R, K))
            columns += [*inst, *arch.columns(fill_mode=[rr.components.FillMode.Solid] * R)]
        return columns


# ---------------------------------------------------------------------- reading back
def _chunks(path: str | Path, blueprint: bool = False):
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    if blueprint:
        stores = reader.blueprints()
        return [] if not stores else list(reader.stream(store=stores[0]))
    return list(reader.stream())


def _to_numpy(a):
    """An Arrow array -> numpy: fixed-size lists become trailing axes, variable lists a stacked
    array when their lengths agree (else a list of arrays); durations in seconds, timestamps in ns."""
    import pyarrow as pa

    t = a.type
    if pa.types.is_fixed_size_list(t):
        inner = _to_numpy(a.flatten())
        return inner.reshape(len(a), t.list_size, *inner.shape[1:])
    if pa.types.is_list(t) or pa.types.is_large_list(t):
        offsets = a.offsets.to_numpy()
        values = _to_numpy(a.flatten())
        offsets = offsets - offsets[0]
        parts = [values[o0:o1] for o0, o1 in zip(offsets[:-1], offsets[1:])]
        lens = {len(p) for p in parts}
        if len(lens) == 1 and isinstance(values, np.ndarray):
            return values.reshape(len(parts), lens.pop(), *values.shape[1:]) if parts else values[:0]
        return parts
    if pa.types.is_duration(t):
        return a.cast(pa.int64()).to_numpy(zero_copy_only=False) / 1e9
    if pa.types.is_timestamp(t):
        return a.cast(pa.int64()).to_numpy(zero_copy_only=False)
    if pa.types.is_string(t) or pa.types.is_large_string(t) or pa.types.is_fixed_size_binary(t):
        return np.array(a.to_pylist(), dtype=object)
    return a.to_numpy(zero_copy_only=False)


def _concat(parts: list):
    if all(isinstance(p, np.ndarray) for p in parts) and len({p.shape[1:] for p in parts}) == 1:
        return np.concatenate(parts)
    out = []
    for p in parts:
        out.extend(list(p))
    return out


def read_entity(path: str | Path, entity: str, static: bool = False) -> dict[str, np.ndarray | list]:
    """The rows of one entity, in logging order: index columns ("iteration", "sim_time" in seconds)
    and components ("Scalars:scalars", "Capsules3D:translations", ...) as numpy arrays with one
    leading row axis (a list of per-row arrays where row lengths differ). static=True: the static
    rows instead. Uses only rerun's chunk reader and pyarrow (no DataFrame extra)."""
    entity = "/" + entity.strip("/")
    cols: dict[str, list] = defaultdict(list)
    for ch in _chunks(path):
        if ch.entity_path != entity or ch.is_static != static:
            continue
        rb = ch.to_record_batch()
        for name in rb.schema.names:
            if name.startswith("rerun.controls"):
                continue
            cols[name].append(_to_numpy(rb.column(name)))
    if not cols:
        raise KeyError(f"{path}: no {'static' if static else 'temporal'} rows for entity {entity}")
    return {k: _concat(v) for k, v in cols.items()}


def read_scalars(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Metric name -> (iterations, values) as metrics.csv names them (per-condition series are
    split back into `<base>_c{i}`; NaN placeholders dropped)."""
    out: dict[str, tuple[list, list]] = defaultdict(lambda: ([], []))
    for ch in _chunks(path):
        e = ch.entity_path
        if not e.startswith("/metrics/") or ch.is_static:
            continue
        rb = ch.to_record_batch()
        if "Scalars:scalars" not in rb.schema.names:
            continue
        it = _to_numpy(rb.column("iteration"))
        vals = _to_numpy(rb.column("Scalars:scalars"))
        if isinstance(vals, list):  # rows of unequal width
            n = max(len(v) for v in vals)
            vals = np.stack([np.pad(v, (0, n - len(v)), constant_values=np.nan) for v in vals])
        if e.startswith("/" + PER_CONDITION_PREFIX):
            base = e[len("/" + PER_CONDITION_PREFIX):]
            keys = [f"{base}_c{i}" for i in range(vals.shape[1])]
        else:
            keys = [e[len("/metrics/"):]]
        for i, k in enumerate(keys):
            ok = np.isfinite(vals[:, i])
            out[k][0].append(it[ok])
            out[k][1].append(vals[ok, i])
    res = {}
    for k, (its, vs) in out.items():
        its, vs = np.concatenate(its), np.concatenate(vs)
        order = np.argsort(its, kind="stable")
        res[k] = (its[order], vs[order])
    return res


def read_summary(path: str | Path) -> dict[str, list[str]]:
    """Entity path -> the sorted timelines of its rows ([] for static-only entities)."""
    out: dict[str, set[str]] = {}
    for ch in _chunks(path):
        out.setdefault(ch.entity_path, set()).update(ch.timeline_names)
    return {e: sorted(t) for e, t in out.items()}


def recording_stats(path: str | Path) -> dict:
    """File size, number of chunks and rows of the recording store, and whether a blueprint came with it."""
    chunks = _chunks(path)
    return {"bytes": Path(path).stat().st_size, "chunks": len(chunks), "rows": sum(c.num_rows for c in chunks),
            "one_row_chunks": sum(c.num_rows == 1 for c in chunks), "entities": len({c.entity_path for c in chunks}),
            "blueprint": bool(_chunks(path, blueprint=True))}


def read_blueprint_views(path: str | Path) -> list[dict[str, str]]:
    """The views of the recording's blueprint: class ("3D", "TimeSeries", ...), name, origin, contents."""
    views: dict[str, dict] = defaultdict(dict)
    fields = {"ViewBlueprint:class_identifier": "class", "ViewBlueprint:display_name": "name",
              "ViewBlueprint:space_origin": "origin", "ViewContents:query": "contents"}
    for ch in _chunks(path, blueprint=True):
        e = ch.entity_path
        if not e.startswith("/view/"):
            continue
        rb = ch.to_record_batch()
        key = e.split("/")[2]
        for col, name in fields.items():
            if col in rb.schema.names:
                vals = [v for v in rb.column(col).to_pylist() if v is not None]
                if vals:
                    views[key][name] = vals[-1] if name == "contents" else vals[-1][0]
    return list(views.values())
