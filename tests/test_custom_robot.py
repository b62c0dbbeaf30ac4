"""A robot and a task added from files alone (README, "Adding a robot and a task"): a URDF given by
path and a task YAML on Hydra's search path. Planar or spatial comes from the robot's joint axes
(or `task.planar`), never from the robot's name or file name."""
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from dgps.config import ConfigError, compose
from robots.planar import moves_in_horizontal_plane
from dgps.task.reaching import ReachingTask
from robots import load_robot

ROOT = Path(__file__).resolve().parents[1]
CONF = ROOT / "conf"
URDF = ROOT / "robots" / "urdf"


def _short_planar_urdf(path: Path) -> Path:
    """planar3 with shorter upper links (0.30 and 0.25 m instead of 0.335 and 0.27)."""
    text = (URDF / "planar3.urdf").read_text()
    for old, new in (('<origin xyz="0.335 0 0"', '<origin xyz="0.30 0 0"'),
                     ('<origin xyz="0.27 0 0"', '<origin xyz="0.25 0 0"')):
        assert text.count(old) == 1
        text = text.replace(old, new)
    path.write_text(text.replace('<robot name="planar3">', '<robot name="short3">'))
    return path


def _task_yaml(conf_dir: Path, urdf: Path) -> None:
    """conf_dir/task/short3.yaml: planar3's task file with this robot and conditions it reaches."""
    robot = load_robot(urdf)
    q0 = [-90.0, 20.0, 2.0]
    conds = []
    for q_deg, obstacle in (([20.0, 50.0, 30.0], [0.6, -0.15]), ([35.0, 30.0, 20.0], [0.62, -0.1])):
        T = robot.fk(torch.tensor([q_deg], dtype=torch.float64) * (math.pi / 180))[0]
        target = [round(float(T[0, 3]), 4), round(float(T[1, 3]), 4),
                  round(math.degrees(math.atan2(float(T[1, 0]), float(T[0, 0]))), 2)]
        conds.append({"q0": q0, "target": target, "obstacle": obstacle})
    task = OmegaConf.load(CONF / "task" / "planar3.yaml")
    task.name, task.robot = "short3", str(urdf)
    task.train, task.test = conds[:1], conds[1:]
    (conf_dir / "task").mkdir(parents=True)
    OmegaConf.save(task, conf_dir / "task" / "short3.yaml")


def _compose(overrides):
    return compose(overrides)


def test_planar_robot_and_task_from_files_builds_and_trains(tmp_path):
    urdf = _short_planar_urdf(tmp_path / "short3.urdf")
    _task_yaml(tmp_path / "conf", urdf)
    search = [f"hydra.searchpath=[file://{tmp_path / 'conf'}]", "task=short3"]
    cfg = _compose(search)
    assert cfg.task.robot == str(urdf) and cfg.task.name == "short3"
    task = ReachingTask.from_config(cfg.task)
    assert task.planar and task.dX == 12 and task.dU == 3
    # the new link lengths are the ones in use: the robot reaches 0.30 + 0.25 + 0.195 m
    T = task.robot.fk(torch.zeros(1, 3, dtype=torch.float64))[0]
    assert float(T[0, 3]) == pytest.approx(0.745)

    run_dir = tmp_path / "run"
    env = dict(os.environ, HYDRA_FULL_ERROR="0")
    p = subprocess.run([sys.executable, "-m", "dgps.train", *search, "iterations=2", "horizon=20", "samples=2",
                        "task.policy.iterations=10", "record=false", "figures=false", "progress=false",
                        f"hydra.run.dir={run_dir}"], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    rows = (run_dir / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 3  # header + two iterations
    assert OmegaConf.load(run_dir / "config_resolved.yaml").task.robot == str(urdf)


def test_spatial_robot_by_path_is_spatial_whatever_its_file_name(tmp_path, monkeypatch):
    # a relative path whose name starts with "planar": the name once decided the features
    (tmp_path / "planar_looking_arm7.urdf").write_text((URDF / "arm7.urdf").read_text())
    monkeypatch.chdir(tmp_path)
    cfg = _compose(["task=arm7", "task.robot=planar_looking_arm7.urdf"])
    task = ReachingTask.from_config(cfg.task)
    # spatial: 2 x 7 joint coordinates and 2 x (3 + 9) pose features (arm7's rotation=matrix)
    assert not task.planar and task.rotation == "matrix" and task.dX == 38


def test_planar_is_read_off_the_joint_axes():
    assert moves_in_horizontal_plane(load_robot("planar3"))
    assert not moves_in_horizontal_plane(load_robot("arm7"))


def test_task_planar_forces_the_features_or_is_refused(tmp_path):
    # planar3 forced spatial: its conditions must then be 6-D targets and 3-D obstacles
    spatial = "{q0:[-90.0,20.0,2.0],target:[0.369,0.651,0.0,0.0,0.0,83.9],obstacle:[0.655,-0.058,0.0]}"
    # (planar3's |g|^2 weights are its 3 planar features': unit weights for the 6 spatial ones)
    cfg = _compose(["task.planar=false", f"task.train=[{spatial}]", "task.test=[]", "task.cost.g_weights=null"])
    task = ReachingTask.from_config(cfg.task)
    assert not task.planar and task.dX == 2 * 3 + 12
    with pytest.raises(ConfigError, match=r"task\.planar = True: .*not move in a horizontal plane"):
        _compose(["task=arm7", "task.planar=true"])
    with pytest.raises(ConfigError, match=r"task\.planar: .*allowed: true, false, null"):
        _compose(["task.planar=auto"])
