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
    from dgps.run.runner import load_for_resume

    (tmp / "last.pt").write_bytes(b"not a checkpoint")
    return load_for_resume(tmp / "last.pt")


def checkpoint_of_other_run(tmp):
    from dataclasses import asdict

    from dgps.algo.mdgps import _check_resumable

    ck = {"config": asdict(to_typed(compose_cfg(["algo=mdgps"])))}
    return _check_resumable(to_typed(compose_cfg(["algo=dmdgps"])), ck, tmp / "last.pt")


def lib(fn):
    return lambda tmp: fn()


def _rollout_bad_q0():
    from dgps.task.sampling import rollout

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
    from dgps.task.samples import SampleBatch

    SampleBatch(torch.zeros(2, 3, 5, 4), torch.zeros(2, 3, 5, 2), torch.zeros(2, 3, 4))


def _supervised_bad_target():
    from dgps.policy.network import GlobalPolicy, supervised_step

    supervised_step(GlobalPolicy(4, 2, (8,)), torch.zeros(10, 4), torch.zeros(10, 3), torch.eye(2).expand(10, 2, 2),
                    iterations=1)


def _dual_no_eps():
    from dgps.lqg import dualist_update
    from dgps.lqg.testing import random_problem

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


def test_a_checkpoint_from_before_a_field_resumes_and_takes_conf_values(tmp_path):
    """A checkpoint's config written before dynamics.numdiff_eps and task.policy.min_var existed (and one lacking a field
    the schema has no default for) still resumes: the missing field takes conf/'s value and, being
    inert unless dynamics.kind=numdiff, is not a difference."""
    from dataclasses import asdict

    from dgps.algo.mdgps import _check_resumable

    new = to_typed(compose_cfg(["iterations=5"]))
    saved = asdict(to_typed(compose_cfg([])))
    del saved["dynamics"]["numdiff_eps"]
    del saved["task"]["policy"]["min_var"]  # added later too; its default 0 is what older runs did
    del saved["task"]["policy"]["precision_clip"]  # likewise
    del saved["task"]["rotation"]  # likewise (log)
    resumed = resume_config(new, saved, ["iterations"])
    assert resumed.dynamics.numdiff_eps == new.dynamics.numdiff_eps and resumed.iterations == 5
    assert resumed.task.policy.min_var == 0.0
    # a field whose absence means what older runs did takes that value, whatever conf/ says now
    newer = to_typed(compose_cfg(["task.rotation=matrix", "task.policy.precision_clip=2"]))
    r2 = resume_config(newer, saved, ["iterations"])
    assert r2.task.rotation == "log" and r2.task.policy.precision_clip == 0.0
    # also when its group is named on the command line (`make sweep-arm7` passes task=arm7)
    assert resume_config(new, saved, ["task", "dynamics"]).task.policy.min_var == 0.0
    _check_resumable(resumed, {"config": saved}, tmp_path / "last.pt")  # no ConfigError
    # a field that does act still refuses, as before
    saved_other = asdict(to_typed(compose_cfg(["algo.chi=0.5"])))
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
