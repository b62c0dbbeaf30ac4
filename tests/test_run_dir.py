"""Run-directory safety: one live run per directory (an flock on <run dir>/.lock; a second start
refuses in one line, exit 2, and touches nothing), no empty directory left by a start that fails,
and the run's files created with the umask's permissions."""
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dgps.run.run_io import (MetricsTable, RunDirInUse, atomic_write_bytes, lock_run_dir, remove_dir_holding_only,
                         save_checkpoint)

ROOT = Path(__file__).resolve().parents[1]
# loop mechanics: the bound scheme does not matter here, and the authors' bounds are the cheapest
# dual solve (the default bounds=mild costs ~80 sweeps per update; it is run by the loop tests)
ARGS = ["iterations=1", "horizon=30", "samples=3", "task.policy.iterations=30", "task.policy.batch_size=64",
        "record=false", "figures=false", "progress=false", "bounds=authors"]
CONFIG_ERROR = "task.obstacle_radius=0"
# a process that takes the lock and keeps it until it is killed
HOLD = "import sys, time; from dgps.run.run_io import lock_run_dir; lock_run_dir(sys.argv[1]); print('locked', flush=True); time.sleep(300)"


def train(run_dir, *extra):
    env = dict(os.environ, HYDRA_FULL_ERROR="0")
    env.pop("DGPS_TEST_KILL_AT", None)
    return subprocess.run([sys.executable, "-m", "dgps.train", *ARGS, *extra, f"hydra.run.dir={run_dir}"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


def one_line(p) -> str:
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    return lines[0]


def mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def current_umask() -> int:
    old = os.umask(0o022)
    os.umask(old)
    return old


# ---------------------------------------------------------------------------------------------- lock
def test_lock_is_exclusive_until_released(tmp_path):
    lock = lock_run_dir(tmp_path)
    with pytest.raises(RunDirInUse) as e:
        lock_run_dir(tmp_path)  # another open file description: flock refuses it even in this process
    msg = str(e.value)
    assert "\n" not in msg and "in use" in msg and f"pid {os.getpid()}" in msg and str(tmp_path) in msg
    lock.release()
    lock.release()  # idempotent
    lock_run_dir(tmp_path).release()


def test_the_lock_of_a_killed_process_does_not_block(tmp_path):
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "locked"
        with pytest.raises(RunDirInUse, match=f"pid {p.pid}"):
            lock_run_dir(tmp_path)
    finally:
        p.kill()
        p.wait()
        p.stdout.close()
    assert (tmp_path / ".lock").is_file()  # the stale file is still there, and does not matter
    lock_run_dir(tmp_path).release()


def test_a_second_start_into_a_live_run_refuses_and_touches_nothing(tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    first = {"config_resolved.yaml": "the first run's config\n", "metrics.csv": "iteration\n0\n"}
    for name, text in first.items():
        (d / name).write_text(text)
    lock = lock_run_dir(d)  # the first run, alive
    try:
        line = one_line(p := train(d))
        assert p.returncode == 2 and "in use by another live run" in line and str(d) in line, line
        assert {n: (d / n).read_text() for n in first} == first
        assert not (d / "checkpoints").exists()
    finally:
        lock.release()
    # the first run is gone: a run starts there, and its files get the umask's permissions
    p = train(d)
    assert p.returncode == 0, p.stderr[-3000:]
    assert (d / "checkpoints" / "last.pt").is_file() and (d / ".lock").is_file()
    want = 0o666 & ~current_umask()
    assert mode(d / "metrics.csv") == want and mode(d / "checkpoints" / "last.pt") == want
    # resuming it while it is live refuses too, and removes the directory Hydra made for that start
    elsewhere = tmp_path / "elsewhere"
    with lock_run_dir(d):
        line = one_line(p := train(elsewhere, f"resume={d}"))
    assert p.returncode == 2 and "in use" in line and str(d) in line, line
    assert not elsewhere.exists()


# ---------------------------------------------------------------------------------------------- empty run dirs
def test_a_config_error_leaves_no_run_directory(tmp_path):
    d = tmp_path / "runs" / "run"
    p = train(d, CONFIG_ERROR)
    assert p.returncode == 2 and "task.obstacle_radius" in one_line(p)
    assert not d.exists() and (tmp_path / "runs").is_dir()


@pytest.mark.parametrize("name,text", [("metrics.csv", "iteration\n0\n"), ("train.log", "an earlier session's log\n"),
                                       ("notes.txt", "")])
def test_a_config_error_keeps_a_directory_holding_anything_else(tmp_path, name, text):
    d = tmp_path / "run"
    d.mkdir()
    (d / name).write_text(text)
    p = train(d, CONFIG_ERROR)
    assert p.returncode == 2 and "task.obstacle_radius" in one_line(p)
    assert (d / name).read_text() == text and (d / ".hydra" / "config.yaml").is_file()


def test_remove_dir_holding_only_removes_nothing_it_was_not_told_of(tmp_path):
    def make(root, *extra):
        (root / ".hydra").mkdir(parents=True)
        for n in ("a.yaml", ".hydra/config.yaml", *extra):
            (root / n).write_text("x")
        return [root / "a.yaml", root / ".hydra" / "config.yaml"]

    files = make(tmp_path / "only")
    assert remove_dir_holding_only(tmp_path / "only", files) and not (tmp_path / "only").exists()
    files = make(tmp_path / "more", ".hydra/other.yaml")
    assert not remove_dir_holding_only(tmp_path / "more", files)
    assert all(f.is_file() for f in files) and (tmp_path / "more" / ".hydra" / "other.yaml").is_file()
    files = make(tmp_path / "folder")
    (tmp_path / "folder" / "checkpoints").mkdir()  # even an empty folder of its own keeps it
    assert not remove_dir_holding_only(tmp_path / "folder", files) and all(f.is_file() for f in files)


# ---------------------------------------------------------------------------------------------- permissions
@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077], ids=["022", "002", "077"])
def test_written_files_get_the_umasks_permissions(tmp_path, umask):
    old = os.umask(umask)
    try:
        atomic_write_bytes(tmp_path / "a.bin", b"x")
        MetricsTable(tmp_path / "metrics.csv").append({"iteration": 0, "final_dist_train": 0.5})
        save_checkpoint(tmp_path / "last.pt", {"iteration": 1, "w": torch.ones(2)})
    finally:
        os.umask(old)
    for name in ("a.bin", "metrics.csv", "last.pt"):
        assert mode(tmp_path / name) == 0o666 & ~umask, (name, oct(mode(tmp_path / name)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.bin", "last.pt", "metrics.csv"]  # no temporaries


def test_resume_logs_into_the_resumed_directory_and_creates_no_other(tmp_path):
    # relative paths from the working directory, where Hydra's default run directory (runs/...) goes
    env = dict(os.environ, HYDRA_FULL_ERROR="0", PYTHONPATH=str(ROOT))
    env.pop("DGPS_TEST_KILL_AT", None)

    def start(*extra):
        return subprocess.run([sys.executable, "-m", "dgps.train", *ARGS, *extra], cwd=tmp_path, env=env,
                              capture_output=True, text=True, timeout=300)

    p = start("hydra.run.dir=runs/first")
    assert p.returncode == 0, p.stderr[-2000:]
    launch = (tmp_path / "runs/first/.hydra/overrides.yaml").read_text()
    p = start("resume=runs/first", "iterations=2")
    assert p.returncode == 0, p.stderr[-2000:]
    assert sorted(d.name for d in (tmp_path / "runs").iterdir()) == ["first"]
    log = (tmp_path / "runs/first/train.log").read_text()
    assert "resumed from runs/first/checkpoints/last.pt at iteration 1" in log
    assert log.count("run directory: ") == 2  # the first session's log kept, the resumed one appended
    assert (tmp_path / "runs/first/.hydra/overrides.yaml").read_text() == launch  # how it was launched
    assert len((tmp_path / "runs/first/metrics.csv").read_text().strip().splitlines()) == 3
