"""Ctrl-C (SIGINT to the run's process group, as a terminal sends it) at start-up and during
training: one line naming where the run stopped, exit 130, no traceback from the parent or the
supervised worker (dgps.run.interrupt, dgps.policy.worker)."""
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from dgps.policy.worker import SupervisedWorker

ROOT = Path(__file__).resolve().parents[1]
# the supervised step (3000 Adam steps in the worker) is most of an iteration: the signal lands in it
# loop mechanics: the bound scheme does not matter here, and the authors' bounds are the cheapest
# dual solve (the default bounds=mild costs ~80 sweeps per update; it is run by the loop tests)
ARGS = ["iterations=50", "horizon=20", "samples=2", "task.policy.iterations=3000", "record=false", "figures=false",
        "progress=false", "bounds=authors"]


def _start(run_dir):
    env = dict(os.environ, HYDRA_FULL_ERROR="0", PYTHONPATH=str(ROOT))
    env.pop("DGPS_TEST_KILL_AT", None)
    # a session of its own: killpg reaches exactly what a terminal's Ctrl-C would
    return subprocess.Popen([sys.executable, "-m", "dgps.train", *ARGS, f"hydra.run.dir={run_dir}"], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _ctrl_c_when(p, path, timeout=300):
    t0 = time.monotonic()
    while not path.exists():
        assert p.poll() is None, p.communicate()[1][-3000:]
        assert time.monotonic() - t0 < timeout, f"{path} did not appear"
        time.sleep(0.02)
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=timeout)
    return p.returncode, err


def _last_line(err):
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert sum(ln.startswith("interrupted") for ln in lines) == 1, err
    return lines[-1]


def test_ctrl_c_during_training_stops_after_a_checkpoint(tmp_path):
    run_dir = tmp_path / "run"
    p = _start(run_dir)
    rc, err = _ctrl_c_when(p, run_dir / "metrics.csv")  # iteration 0 done: iteration 1 is running
    line = _last_line(err)
    assert rc == 130, err
    done = len((run_dir / "metrics.csv").read_text().strip().splitlines()) - 1
    assert done >= 1
    assert line == (f"interrupted at iteration {done}; checkpoint in {run_dir}/checkpoints/last.pt; "
                    f"resume with: python -m dgps.train resume={run_dir}")
    assert line in (run_dir / "train.log").read_text()


def test_ctrl_c_at_start_up_leaves_no_run_directory(tmp_path):
    run_dir = tmp_path / "run"
    p = _start(run_dir)
    # Hydra has made the directory; the config's validation (seconds of imports) is still to come
    rc, err = _ctrl_c_when(p, run_dir / ".hydra" / "overrides.yaml")
    assert _last_line(err) == "interrupted during start-up; nothing was run"
    assert rc == 130, err
    assert not run_dir.exists()


def _adam_args(iterations):
    """A one-layer (2 x 7 + bias) fit of 5 zero samples: `packed_adam_loop`'s arguments."""
    theta = torch.zeros(2 * (7 + 1), dtype=torch.float64)
    P = torch.eye(2, dtype=torch.float64).expand(5, 2, 2).clone()
    return (theta, theta.clone(), theta.clone(), torch.zeros(()), [(2, 7)], torch.zeros(5, 7, dtype=torch.float64),
            torch.zeros(5, 2, dtype=torch.float64), P, None, iterations, 3,
            dict(lr=1e-3, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0))


def test_the_supervised_worker_ignores_ctrl_c(capfd):
    """The child is out of the terminal's process group, and a SIGINT sent to it anyway is ignored:
    it serves on, no traceback (the parent decides when to stop)."""
    with SupervisedWorker(threads=1) as w:
        pid = w._proc.pid
        assert os.getpgid(pid) != os.getpgid(0)
        time.sleep(0.5)  # into its start-up (torch's import)
        os.kill(pid, signal.SIGINT)
        os.kill(pid, signal.SIGINT)
        w.run(*_adam_args(3))
        assert w._proc.pid == pid and w._proc.poll() is None  # the same child, alive
    assert "Traceback" not in capfd.readouterr().err


@pytest.mark.parametrize("when", ["pipe closed", "answer unread"])
def test_the_worker_exits_quietly_when_the_parent_goes(when, capfd):
    w = SupervisedWorker(threads=1)
    if when == "answer unread":  # the parent stopped mid-step: the child's answer finds no reader
        pickle.dump(_adam_args(2000), w._send)
        w._send.flush()
        w._recv.close()
    w._close_pipes()
    assert w._proc.wait(timeout=60) == 0
    assert "Traceback" not in capfd.readouterr().err
