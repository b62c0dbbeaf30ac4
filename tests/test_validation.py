"""Table of bad inputs (configs, robot files, conditions, tensor shapes): each is rejected with a
ValueError that names the field; on the command line with one line on stderr, exit 2, no traceback."""
import math
import os
import subprocess
import sys

import pytest
import torch

from dgps.config import ConfigError, compose_dict, resume_config, to_typed

GOOD_COND = "{q0:[-90.0,20.0,2.0],target:[0.369,0.651,83.9],obstacle:[0.655,-0.058]}"


def compose_cfg(overrides):
    return compose_dict(overrides)


def cfg(*overrides):
    return lambda tmp: to_typed(compose_cfg(list(overrides)))


def cond(q0="[-90.0,20.0,2.0]", target="[0.369,0.651,83.9]", obstacle="[0.655,-0.058]", split="train"):
    return cfg(f"task.{split}=[{{q0:{q0},target:{target},obstacle:{obstacle}}}]")


def bad_urdf(tmp):
    p = tmp / "broken.urdf"
    p.write_text("<robot name='x'><link name='a'/><joint name='j' type='revolute'>")
    return to_typed(compose_cfg([f"task.robot={p}"]))


def resume_changed(tmp):
    new = to_typed(compose_cfg(["samples=4"]))
    from dataclasses import asdict

    saved = asdict(to_typed(compose_cfg([])))
    return resume_config(new, saved, ["samples"])


def corrupt_checkpoint(tmp):
    from dgps.run.checkpoint import load_for_resume

    (tmp / "last.pt").write_bytes(b"not a checkpoint")
    return load_for_resume(tmp / "last.pt")


def _checkpoint_of_format(path, fmt):
    """A minimal checkpoint file at `path` whose "format" is `fmt` (None: no format key, as the
    first checkpoints had), with the current config."""
    from dataclasses import asdict

    from dgps.run.run_io import save_checkpoint

    ck = {"iteration": 1, "policy": {}, "config": asdict(to_typed(compose_cfg([])))}
    if fmt is not None:
        ck["format"] = fmt
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(path, ck)
    return path


def old_format_checkpoint(tmp):
    from dgps.run.checkpoint import load_for_resume

    return load_for_resume(_checkpoint_of_format(tmp / "last.pt", 2))


def checkpoint_of_other_run(tmp):
    from dataclasses import asdict

    from dgps.run.checkpoint import _check_resumable

    ck = {"config": asdict(to_typed(compose_cfg(["algo=mdgps"])))}
    return _check_resumable(to_typed(compose_cfg(["algo=dmdgps"])), ck, tmp / "last.pt")


def lib(fn):
    return lambda tmp: fn()


def _rollout_bad_q0():
    from dgps.task.rollouts import rollout

    rollout(lambda q, qd, u: (q, qd), lambda q, qd: q, torch.zeros(3), torch.zeros(3), 2, lambda t, x: x)


def _action_bad_k():
    from dgps.task.sampling import linear_gaussian_action

    linear_gaussian_action(torch.zeros(2, 5, 3, 4), torch.zeros(2, 5, 2), torch.zeros(2, 5, 3, 3), torch.zeros(2, 5, 3))


def _policy_bad_K():
    from dgps.lqg import LinearGaussianPolicy

    LinearGaussianPolicy(torch.zeros(2, 5, 3), torch.zeros(2, 5, 3), torch.eye(3).expand(2, 5, 3, 3))


def _dynamics_bad_cov():
    from dgps.lqg import LinearGaussianDynamics

    LinearGaussianDynamics(torch.zeros(1, 4, 2, 3), torch.zeros(1, 4, 2), torch.eye(3).expand(1, 4, 3, 3),
                           torch.zeros(1, 2), torch.eye(2)[None])


def _samples_bad_cost():
    from dgps.task.sampling import SampleBatch

    SampleBatch(torch.zeros(2, 3, 5, 4), torch.zeros(2, 3, 5, 2), torch.zeros(2, 3, 4))


def _supervised_bad_target():
    from dgps.policy.network import GlobalPolicy, supervised_step

    supervised_step(GlobalPolicy(4, 2, (8,)), torch.zeros(10, 4), torch.zeros(10, 3), torch.eye(2).expand(10, 2, 2),
                    iterations=1)


def _dual_no_eps():
    from dgps.lqg import dualist_update
    from tests.lqg_problems import random_problem

    dyn, cost, prior, _, _ = random_problem(1, 3, 2, 1)
    dualist_update(dyn, cost, prior)


def _metrics_nan():
    import tempfile

    from dgps.run.run_io import MetricsTable

    MetricsTable(os.path.join(tempfile.mkdtemp(), "m.csv")).append({"iteration": 0, "final_dist_train": math.nan})


CASES = [
    # (id, action(tmp_path), substrings the one-line message must contain)
    ("q0-length", cond(q0="[-90.0,20.0]"), ["task.train[0].q0", "3"]),
    ("target-length", cond(target="[0.3,0.6]"), ["task.train[0].target"]),
    ("obstacle-length", cond(obstacle="[0.6,0.0,0.1]"), ["task.train[0].obstacle"]),
    ("obstacle-overlaps-arm", cond(obstacle="[0.0,-0.2]"), ["task.train[0].obstacle", "overlaps"]),
    ("target-out-of-reach", cond(target="[1.0,0.2,0.0]"), ["task.train[0].target", "reach", "0.800"]),
    ("q0-beyond-limits", cond(q0="[-150.0,20.0,2.0]"), ["task.train[0].q0", "joint limits"]),
    ("test-condition-overlap", cond(obstacle="[0.0,-0.3]", split="test"), ["task.test[0].obstacle"]),
    ("target-nan", cond(target="[nan,0.6,80.0]"), ["task.train[0].target", "finite"]),
    ("arm7-obstacle-overlap", cfg("task=arm7", "task.test=[]",
                                  "task.train=[{q0:[20.0,50.0,35.0,75.0,0.0,0.0,0.0],"
                                  "target:[0.525,0.187,-0.136,106.0,3.0,-63.1],obstacle:[0.0,0.0,0.0]}]"),
     ["task.train[0].obstacle", "overlaps"]),
    ("arm7-q0-length", cfg("task=arm7", "task.test=[]", "task.train=[" + GOOD_COND + "]"), ["task.train[0].q0"]),
    ("urdf-missing", cfg("task.robot=/nonexistent/arm.urdf"), ["task.robot", "not found"]),
    ("urdf-malformed", bad_urdf, ["task.robot", "cannot be loaded"]),
    ("robot-unknown", cfg("task.robot=hexapod"), ["task.robot", "planar3"]),
    ("device-unknown", cfg("device=tpu"), ["device", "cpu"]),
    ("device-bad-index", cfg("device=cuda:x"), ["device"]),
    ("n_good-zero", cfg("algo.n_good=0"), ["algo.n_good", ">= 1"]),
    ("n_bad-zero", cfg("algo.n_bad=0"), ["algo.n_bad"]),
    ("n_good+n_bad>samples", cfg("samples=3", "algo.n_good=2", "algo.n_bad=2"), ["algo.n_good + algo.n_bad", "3"]),
    ("dt-inf", cfg("task.dt=inf"), ["task.dt", "finite"]),
    ("g_weights-negative", cfg("task.cost.g_weights=[1.0,-1.0]"), ["task.cost.g_weights"]),
    ("g_weights-wrong-length", cfg("task.cost.g_weights=[1.0,1.0]"), ["task.cost.g_weights", "expected 3"]),
    ("checkpoint_every-zero", cfg("checkpoint_every=0"), ["checkpoint_every"]),
    ("record_stride-zero", cfg("record_stride=0"), ["record_stride"]),
    ("no-train-conditions", cfg("task.train=[]"), ["task.train"]),
    ("obstacle_radius-zero", cfg("task.obstacle_radius=0"), ["task.obstacle_radius"]),
    ("init_step_mult-outside", cfg("algo.init_step_mult=10"), ["algo.init_step_mult"]),
    ("em_iters-zero", cfg("dynamics.em_iters=0"), ["dynamics.em_iters"]),
    ("batch_size-zero", cfg("task.policy.batch_size=0"), ["task.policy.batch_size"]),
    ("curvature-unknown", cfg("task.cost.curvature=weird"), ["task.cost.curvature"]),
    ("algo-unknown", cfg("algo.name=ppo"), ["algo.name"]),
    ("prior_strength-zero", cfg("dynamics.prior_strength=0"), ["dynamics.prior_strength"]),
    ("horizon-not-int", cfg("horizon=abc"), ["horizon"]),
    ("w6-negative", cfg("task.cost.w6=-1"), ["task.cost.w6"]),
    ("resume-changes-field", resume_changed, ["samples", "4", "6"]),
    ("resume-corrupt-checkpoint", corrupt_checkpoint, ["resume", "not a readable checkpoint"]),
    ("resume-old-format", old_format_checkpoint, ["resume", "last.pt", "has format 2", "reads format 3",
                                                  "start a new run"]),
    ("resume-other-run", checkpoint_of_other_run, ["algo.", "checkpoint"]),
    ("shape-rollout-q0", lib(_rollout_bad_q0), ["q0"]),
    ("shape-action-k", lib(_action_bad_k), ["k", "[B, T, dU]"]),
    ("shape-policy-K", lib(_policy_bad_K), ["K", "[M, T, dU, dX]"]),
    ("shape-dynamics-cov", lib(_dynamics_bad_cov), ["cov"]),
    ("shape-samples-cost", lib(_samples_bad_cost), ["cost", "[M, N, T]"]),
    ("shape-supervised-target", lib(_supervised_bad_target), ["mu_target"]),
    ("dual-missing-eps", lib(_dual_no_eps), ["eps"]),
    ("metrics-nan", lib(_metrics_nan), ["final_dist_train", "not finite"]),
]


def test_table_is_large_and_distinct():
    assert len(CASES) >= 25 and len({c[0] for c in CASES}) == len(CASES)


@pytest.mark.parametrize("action,needles", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_rejected_naming_the_field(tmp_path, action, needles):
    with pytest.raises(ValueError) as e:
        action(tmp_path)
    msg = str(e.value)
    assert "\n" not in msg.strip(), msg
    for n in needles:
        assert n in msg, (n, msg)


def test_cuda_requested_without_cuda():
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ConfigError, match=r"device = 'cuda'.*not available"):
        to_typed(compose_cfg(["device=cuda"]))


def test_shipped_conditions_pass_the_robot_checks():
    for task in ("planar3", "arm7"):
        c = to_typed(compose_cfg([f"task={task}"]))
        assert len(c.task.train) == 4


@pytest.mark.parametrize("args,field", [
    (["task.train=[{q0:[-90.0,20.0,2.0],target:[0.369,0.651,83.9],obstacle:[0.0,-0.2]}]"], "task.train[0].obstacle"),
    (["resume=/nonexistent/run"], "resume"),
])
def test_cli_one_line_exit_2(tmp_path, args, field):
    env = dict(os.environ, HYDRA_FULL_ERROR="0")
    p = subprocess.run([sys.executable, "-m", "dgps.train", *args, f"hydra.run.dir={tmp_path}/run"],
                       capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and field in lines[0] and "Traceback" not in p.stderr, p.stderr


@pytest.mark.parametrize("fmt", [None, 1, 2, 4, "3"])
def test_a_checkpoint_of_another_format_is_refused_naming_file_format_and_what_to_do(tmp_path, fmt):
    """No reading of older checkpoints: a format other than CHECKPOINT_FORMAT is one ConfigError line."""
    from dgps.run.checkpoint import CHECKPOINT_FORMAT, load_for_resume

    assert CHECKPOINT_FORMAT == 3
    path = _checkpoint_of_format(tmp_path / "checkpoints" / "last.pt", fmt)
    with pytest.raises(ConfigError) as e:
        load_for_resume(path)
    msg = str(e.value)
    found = "no format number" if fmt is None else f"format {fmt!r}"
    assert msg == (f"config error: resume: the checkpoint {str(path)!r} has {found}; this version reads format 3 "
                   "only: start a new run (another run directory) instead of resuming this one")
    # this version's own format loads
    assert load_for_resume(_checkpoint_of_format(tmp_path / "new.pt", CHECKPOINT_FORMAT))["iteration"] == 1


def test_cli_refuses_a_checkpoint_of_another_format_in_one_line(tmp_path):
    run_dir = tmp_path / "run"
    _checkpoint_of_format(run_dir / "checkpoints" / "last.pt", 2)
    env = dict(os.environ, HYDRA_FULL_ERROR="0")
    p = subprocess.run([sys.executable, "-m", "dgps.train", f"resume={run_dir}"],
                       capture_output=True, text=True, env=env, timeout=300, cwd=tmp_path)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "has format 2" in lines[0] and "start a new run" in lines[0], p.stderr
    assert "Traceback" not in p.stderr


def test_a_resumed_run_keeps_its_checkpointed_config_but_the_run_control_fields(tmp_path):
    """resume_config: the checkpoint's config, with only RUN_CONTROL_FIELDS from the new one;
    _check_resumable: a checkpoint continues only the run it came from."""
    from dataclasses import asdict

    from dgps.run.checkpoint import _check_resumable

    saved = asdict(to_typed(compose_cfg(["seed=4"])))
    new = to_typed(compose_cfg(["iterations=5", "progress=false", "seed=9"]))
    resumed = resume_config(new, saved, ["iterations", "progress"])
    assert resumed.iterations == 5 and resumed.progress is False and resumed.seed == 4
    assert {k: v for k, v in asdict(resumed).items() if k not in ("iterations", "progress")} == \
           {k: v for k, v in saved.items() if k not in ("iterations", "progress")}
    _check_resumable(resumed, {"config": saved}, tmp_path / "last.pt")  # no ConfigError
    # a field that changes the numbers refuses
    saved_other = asdict(to_typed(compose_cfg(["seed=4", "algo.chi=0.5"])))
    with pytest.raises(ConfigError, match="algo.chi"):
        _check_resumable(resumed, {"config": saved_other}, tmp_path / "last.pt")


def test_an_old_run_directory_config_still_loads_for_eval(tmp_path):
    from omegaconf import OmegaConf

    from dgps.eval import load_run_config
    from dgps.run.run_io import RESOLVED_CONFIG_NAME, write_resolved_config

    write_resolved_config(tmp_path, to_typed(compose_cfg(["seed=3"])))
    raw = OmegaConf.load(tmp_path / RESOLVED_CONFIG_NAME)
    del raw.dynamics["numdiff_eps"]
    OmegaConf.save(raw, tmp_path / RESOLVED_CONFIG_NAME)
    c = load_run_config(tmp_path)
    assert c.seed == 3 and c.dynamics.numdiff_eps == to_typed(compose_cfg([])).dynamics.numdiff_eps
