"""Crash safety: runs killed (SIGKILL) mid-sampling, mid-solve, mid-checkpoint-write and after the
metrics write, or stopped by SIGTERM, resume to metrics and weights bitwise equal to an uninterrupted
run of the same seed (CPU); the pipelined loop equals the sequential one. Kill points come from
DGPS_TEST_KILL_AT, read by the test entry point tests/crash_entry.py (a callback of `dgps.run.runner.run`
and a wrapper of its rollout engine)."""
import csv
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dgps.run.run_io import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
# loop mechanics: the bound scheme does not matter here, and the authors' bounds are the cheapest
# dual solve (the default bounds=mild costs ~80 sweeps per update; it is run by the loop tests)
ARGS = ["iterations=3", "horizon=25", "samples=3", "task.policy.iterations=30", "task.policy.batch_size=64",
        "record=false", "figures=false", "progress=false", "bounds=authors"]


def train(run_dir, *extra, kill=None, env_extra=None):
    env = dict(os.environ, HYDRA_FULL_ERROR="0")
    env.pop("DGPS_TEST_KILL_AT", None)
    if kill:
        env["DGPS_TEST_KILL_AT"] = kill
    env.update(env_extra or {})
    entry = "tests.crash_entry" if kill else "dgps.train"  # the kill points are the test entry's callback
    return subprocess.run([sys.executable, "-m", entry, *ARGS, *extra, f"hydra.run.dir={run_dir}"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)


def metrics(run_dir):
    with open(Path(run_dir) / "metrics.csv") as fh:
        return [{k: v for k, v in r.items() if not k.startswith("seconds_")} for r in csv.DictReader(fh)]


def weights(path):
    return torch.load(path, map_location="cpu")


def assert_same_run(a, b):
    ma, mb = metrics(a), metrics(b)
    assert len(ma) == len(mb) == 3
    for ra, rb in zip(ma, mb):
        diff = {k: (ra[k], rb.get(k)) for k in ra if ra[k] != rb.get(k)}
        assert not diff, diff
    for name in ("policy_iter002.pt", "policy_iter001.pt"):
        wa, wb = weights(Path(a) / "checkpoints" / name), weights(Path(b) / "checkpoints" / name)
        assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa), name
    ca, cb = (load_checkpoint(Path(d) / "checkpoints" / "last.pt") for d in (a, b))
    assert all(torch.equal(ca["optimizer"]["state"][i]["exp_avg"], cb["optimizer"]["state"][i]["exp_avg"])
               for i in ca["optimizer"]["state"])
    assert torch.equal(ca["local"]["K"], cb["local"]["K"]) and torch.equal(ca["eta"], cb["eta"])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    d = tmp_path_factory.mktemp("reference")
    p = train(d)
    assert p.returncode == 0, p.stderr[-3000:]
    return d


def killed(p):
    return p.returncode == -signal.SIGKILL


def test_sigkill_at_several_points_then_resume_is_bitwise_identical(reference, tmp_path):
    d = tmp_path / "run"
    ck = d / "checkpoints" / "last.pt"
    # mid-sampling: iteration 2's rollouts computed, their samples not yet returned; the pipeline
    # thread runs them beside iteration 1's supervised step (before iteration 1's checkpoint)
    p = train(d, kill="iteration=2,phase=sampling,after=rollout")
    assert killed(p), p.stderr[-2000:]
    assert load_checkpoint(ck)["iteration"] == 1 and len(metrics(d)) == 1
    # mid-solve: iteration 1 entering the dual solve
    p = train(d, kill="iteration=1,phase=dual_solve")
    assert killed(p), p.stderr[-2000:]
    assert load_checkpoint(ck)["iteration"] == 1
    # mid-checkpoint-write: the new checkpoint is a complete temporary file, not yet renamed
    p = train(d, kill="iteration=1,phase=checkpoint_write")
    assert killed(p), p.stderr[-2000:]
    assert load_checkpoint(ck)["iteration"] == 1
    assert list((d / "checkpoints").glob(".last.pt.*.tmp")), "the kill should leave the temporary file"
    assert len(metrics(d)) == 2  # metrics.csv is ahead of the checkpoint here
    # after metrics.csv got iteration 2's row, before its checkpoint
    p = train(d, kill="iteration=2,phase=metrics_write")
    assert killed(p), p.stderr[-2000:]
    assert not list((d / "checkpoints").glob(".*.tmp"))  # the resume cleaned up
    assert load_checkpoint(ck)["iteration"] == 2 and len(metrics(d)) == 3
    p = train(d)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "resumed from" in p.stdout + p.stderr
    assert_same_run(reference, d)


def test_sigterm_stops_after_a_consistent_checkpoint_and_resume_dir_continues(reference, tmp_path):
    d = tmp_path / "run"
    p = train(d, kill="iteration=1,phase=dual_solve,signal=TERM")
    assert p.returncode == 128 + signal.SIGTERM, p.stderr[-2000:]
    assert "stopped by signal" in p.stdout + p.stderr
    ck = load_checkpoint(d / "checkpoints" / "last.pt")
    assert ck["iteration"] == 2 and len(ck["metrics"]) == 2 and len(metrics(d)) == 2  # iteration 1 finished
    # a resumed run keeps its config: changing a field that matters is refused in one line
    p = train(tmp_path / "elsewhere", f"resume={d}", "samples=4")
    assert p.returncode == 2 and "samples" in p.stderr and "Traceback" not in p.stderr, p.stderr
    # resume=<dir> writes into that directory, whatever hydra.run.dir says
    p = train(tmp_path / "elsewhere", f"resume={d}")
    assert p.returncode == 0, p.stderr[-3000:]
    assert not (tmp_path / "elsewhere" / "checkpoints").exists()
    assert_same_run(reference, d)


def test_resume_in_process_keeps_the_first_recording(tmp_path):
    from dgps.run.runner import run
    from dgps.run.recording import read_summary
    from tests.loop_helpers import small_config

    run(small_config("iterations=1", "figures=false", "horizon=20"), tmp_path)
    first = (tmp_path / "rollouts.rrd").read_bytes()
    rows = run(small_config("iterations=2", "figures=false", "horizon=20"), tmp_path)
    assert [r["iteration"] for r in rows] == [0, 1]
    assert (tmp_path / "rollouts.rrd").read_bytes() == first
    assert "/world/train_0/sample_0/arm" in read_summary(tmp_path / "rollouts.resume1.rrd")


def test_linear_gaussian_objects_roundtrip_bitwise_with_cached_factors():
    from dgps.lqg import dualist_update
    from tests.lqg_problems import random_problem
    from dgps.run.checkpoint import _lg_dict, _lg_obj

    dyn, cost, prior, good, bad = random_problem(2, 6, 3, 2, seed=3)
    pol = dualist_update(dyn, cost, prior, good, bad, eps=1.0, chi=3.0, xi=5.0).policy
    for obj in (pol, dyn, cost):
        back = _lg_obj(_lg_dict(obj), "cpu")
        assert type(back) is type(obj)
        for n, t in obj._all_tensors().items():
            assert torch.equal(getattr(back, n), t), n


def test_pipeline_off_gives_the_same_run(reference, tmp_path):
    """pipeline=false (steps 3-4 of iteration k+1 after iteration k, not beside its steps 9-10):
    metrics and weights bitwise those of the default pipelined run."""
    d = tmp_path / "sequential"
    p = train(d, "pipeline=false")
    assert p.returncode == 0, p.stderr[-3000:]
    assert_same_run(reference, d)
