"""Rerun recordings (dgps.run.recording): link geometry from the URDF, blueprint, batched columns, reader."""
import numpy as np
import pytest
import torch

from dgps.run.recording import (RolloutRecorder, read_blueprint_views, read_entity, read_scalars, read_summary,
                            recording_stats)
from robots import load_robot

C, N, T1, DT, STRIDE = 2, 2, 13, 0.03, 4
STEPS = np.array([0, 4, 8, 12])  # every STRIDE-th step of 0..12 (the last one included)
NAMES = ["train_0", "train_1"]


def _q(robot, seed=0):
    g = torch.Generator().manual_seed(seed)
    return 0.6 * torch.randn(C, N, T1, robot.n_joints, generator=g, dtype=torch.float64)


def _record(path, robot, iterations=2, flush_every=10, with_robot=True, metrics=True):
    """The loop's calls for a tiny run: scene, sample and policy rollouts, metrics per iteration."""
    rec = RolloutRecorder(path, run_name="t", time_stride=STRIDE, robot=robot if with_robot else None,
                          flush_every=flush_every)
    rec.log_scene(np.zeros((C, 3)), np.ones((C, 3)), 0.05, 0.4, NAMES)
    logged = []
    for k in range(iterations):
        q = _q(robot, k)
        pts = robot.link_poses(q)[..., :3, 3].numpy()
        rec.log_rollouts(k, NAMES, pts, DT, good=np.array([[0], [1]]), bad=np.array([[1], [0]]),
                         q=q if with_robot else None)
        rec.log_rollouts(k, NAMES, pts[:, :1], DT, label="policy", q=q[:, :1] if with_robot else None)
        m = {"iteration": k, "final_dist_train": 1.0 / (k + 1), "mean_sample_cost": 1e5 - k,
             "kl_prior_c0": 3.0 + k, "kl_prior_c1": 4.0 + k, "status_c0": "ok", "not_finite": float("nan")}
        if metrics:
            rec.log_metrics(k, m)
        logged.append((q, pts, m))
    rec.close()
    return logged


@pytest.mark.parametrize("robot_name, kind", [("planar3", "Cylinders3D"), ("arm7", "Capsules3D")])
def test_links_are_the_urdf_collision_shapes_posed_by_forward_kinematics(tmp_path, robot_name, kind):
    robot = load_robot(robot_name)
    path = tmp_path / "r.rrd"
    logged = _record(path, robot)
    summary = read_summary(path)
    for label in ("sample_0", "sample_1", "policy"):
        assert summary[f"/world/train_1/{label}/links"] == ["iteration", "sim_time"]
    e = read_entity(path, "world/train_1/sample_0/links")
    K = len(robot.collision_shapes)
    assert K > 0 and e[f"{kind}:quaternions"].shape == (2 * len(STEPS), K, 4)
    np.testing.assert_array_equal(e["iteration"], np.repeat([0, 1], len(STEPS)))
    np.testing.assert_allclose(e["sim_time"], np.tile(STEPS * DT, 2), atol=1e-9)
    np.testing.assert_allclose(e[f"{kind}:lengths"][0], [s.length for s in robot.collision_shapes], rtol=1e-6)
    np.testing.assert_allclose(e[f"{kind}:radii"][0], [s.radius for s in robot.collision_shapes], rtol=1e-6)
    # the poses are those of the robot's collision shapes at the recorded steps of iteration 1
    T = robot.shape_poses(logged[1][0][1, 0, STEPS]).numpy()  # [S, K, 4, 4]
    quat = e[f"{kind}:quaternions"][len(STEPS):].astype(np.float64)
    from scipy.spatial.transform import Rotation
    R = Rotation.from_quat(quat.reshape(-1, 4)).as_matrix().reshape(len(STEPS), K, 3, 3)
    np.testing.assert_allclose(R, T[..., :3, :3], atol=1e-5)
    if kind == "Cylinders3D":  # centred on the shape's origin
        where = e["Cylinders3D:centers"][len(STEPS):]
        expect = T[..., :3, 3]
    else:  # rerun's capsule starts at its translation and runs along its +z axis
        where = e["Capsules3D:translations"][len(STEPS):]
        L = np.array([s.length for s in robot.collision_shapes])
        expect = T[..., :3, 3] - T[..., :3, 2] * L[:, None] / 2
    np.testing.assert_allclose(where, expect, atol=1e-5)
    # the sample's colour follows its good / bad label (train_1: sample 0 bad) on every shape
    assert np.all(e[f"{kind}:colors"] == e[f"{kind}:colors"][0, 0])


def test_recording_carries_the_default_blueprint(tmp_path):
    robot = load_robot("planar3")
    path = tmp_path / "r.rrd"
    _record(path, robot, iterations=1)
    views = read_blueprint_views(path)
    assert recording_stats(path)["blueprint"]
    spatial = [v for v in views if v["class"] == "3D"]
    assert len(spatial) == 1 and spatial[0]["origin"] == "world"
    series = {v["name"]: v["contents"] for v in views if v["class"] == "TimeSeries"}
    assert "metrics/final_dist_train" in series["distance to target [m]"]
    assert "metrics/mean_sample_cost" in series["mean sample cost"]
    assert "metrics/safe_cost_total" in series["safe-distance cost of the samples"]


def test_columns_are_sent_in_batches(tmp_path):
    robot = load_robot("planar3")
    batched, per_iteration = tmp_path / "b.rrd", tmp_path / "p.rrd"
    _record(batched, robot, iterations=3, flush_every=10)
    _record(per_iteration, robot, iterations=3, flush_every=1)
    b, p = recording_stats(batched), recording_stats(per_iteration)
    # one chunk per entity for the whole (3-iteration) run; one-row chunks only for static data
    assert b["chunks"] == b["entities"]
    static = sum(1 for ts in read_summary(batched).values() if not ts)
    assert b["one_row_chunks"] == static
    # the arm of one sample: 3 iterations x 4 recorded steps in one chunk
    from rerun.chunk import RrdReader
    arm = [ch for ch in RrdReader(str(batched)).stream() if ch.entity_path == "/world/train_0/sample_0/arm"]
    assert len(arm) == 1 and arm[0].num_rows == 3 * len(STEPS)
    # flushing every iteration: one chunk per temporal entity and iteration, same rows
    temporal = b["entities"] - static
    assert p["chunks"] == static + 3 * temporal and p["rows"] == b["rows"]
    assert b["bytes"] < p["bytes"]


def test_reader_returns_the_logged_values(tmp_path):
    robot = load_robot("planar3")
    path = tmp_path / "r.rrd"
    logged = _record(path, robot, iterations=3, flush_every=2)  # two batches: iterations 0-1, then 2
    s = read_scalars(path)
    np.testing.assert_array_equal(s["final_dist_train"][0], [0, 1, 2])
    np.testing.assert_allclose(s["final_dist_train"][1], [1.0, 0.5, 1 / 3])
    np.testing.assert_allclose(s["mean_sample_cost"][1], [1e5, 1e5 - 1, 1e5 - 2])
    # per-condition metrics: one entity with a series per condition, read back under their csv names
    np.testing.assert_allclose(s["kl_prior_c0"][1], [3, 4, 5])
    np.testing.assert_allclose(s["kl_prior_c1"][1], [4, 5, 6])
    assert "/metrics/per_condition/kl_prior" in read_summary(path)
    assert "status_c0" not in s and "not_finite" not in s and "iteration" not in s
    # the skeleton: base .. end effector at the recorded steps
    arm = read_entity(path, "world/train_1/sample_1/arm")
    strips = arm["LineStrips3D:strips"]  # [rows, 1 strip, P, 3]
    assert strips.shape == (3 * len(STEPS), 1, robot.n_joints + 2, 3)
    np.testing.assert_allclose(strips[2 * len(STEPS):, 0], logged[2][1][1, 1, STEPS], atol=1e-6)
    # the end-effector trace: every step, one row per iteration
    trace = read_entity(path, "world/train_0/policy/ee_trace")
    np.testing.assert_array_equal(trace["iteration"], [0, 1, 2])
    np.testing.assert_allclose(trace["LineStrips3D:strips"][1, 0], logged[1][1][0, 0, :, -1], atol=1e-6)
    # static scene
    assert "Cylinders3D:radii" in read_entity(path, "world/train_0/obstacle", static=True)


def test_without_the_robot_only_the_skeleton_is_recorded(tmp_path):
    robot = load_robot("planar3")
    path = tmp_path / "r.rrd"
    _record(path, robot, with_robot=False)
    summary = read_summary(path)
    assert summary["/world/train_0/sample_0/arm"] == ["iteration", "sim_time"]
    assert not any(e.endswith("/links") for e in summary)


def test_q_alone_is_enough_with_the_robot(tmp_path):
    robot = load_robot("arm7")
    path = tmp_path / "r.rrd"
    q = _q(robot)
    rec = RolloutRecorder(path, time_stride=STRIDE, robot=robot)
    rec.log_rollouts(0, NAMES, None, DT, q=q)
    rec.close()
    arm = read_entity(path, "world/train_0/sample_1/arm")
    np.testing.assert_allclose(arm["LineStrips3D:strips"][:, 0], robot.link_poses(q)[0, 1, STEPS, :, :3, 3],
                               atol=1e-6)
    assert "Capsules3D:translations" in read_entity(path, "world/train_0/sample_1/links")
    with pytest.raises(ValueError, match="needs arm_points"):
        RolloutRecorder(tmp_path / "x.rrd").log_rollouts(0, NAMES, None, DT, q=q)


def test_disabled_recorder_does_nothing(tmp_path):
    rec = RolloutRecorder(None)
    rec.log_scene(np.zeros((1, 3)), np.zeros((1, 3)), 0.1, 0.1, ["train_0"])
    rec.log_rollouts(0, ["train_0"], np.zeros((1, 1, 3, 5, 3)), DT)
    rec.log_metrics(0, {"a": 1.0})
    rec.close()
    assert list(tmp_path.iterdir()) == []
