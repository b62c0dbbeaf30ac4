"""A mistyped key or config-group option on the command line names the nearest valid ones: one line
on stderr, exit 2, no traceback, no run directory (dgps.run.cli_keys.check_overrides, dgps.train.cli)."""
import os
import subprocess
import sys
from dataclasses import asdict

import pytest
from omegaconf import OmegaConf

from dgps.config import Config, ConfigError, compose_dict, flatten
from dgps.run.cli_keys import check_overrides, config_groups, find_unknown_key, suggest_keys, suggest_options

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))


@pytest.mark.parametrize("typo,expected", [
    ("iteratons", ["iterations"]),
    ("algoo", ["algo"]),
    ("algo.base_kl_stp", ["algo.base_kl_step"]),
    ("dynamics.fit_stat", ["dynamics.fit_state"]),
    ("task.policy.bach_size", ["task.policy.batch_size"]),
    ("task.train.0.q00", ["task.train.0.q0"]),  # a list element's fields
    ("tsk.cost.w4", ["task.cost.w4"]),  # a typo high up keeps the valid rest of the key
])
def test_nearest_key(typo, expected):
    assert suggest_keys(typo) == expected


def test_nested_candidates_are_fields_of_that_level():
    suggestions = suggest_keys("task.cost.w44")
    assert "task.cost.w4" in suggestions and suggestions[0] == "task.cost.w4"
    assert all(s.startswith("task.cost.") for s in suggestions)


def test_config_groups_are_top_level_candidates():
    assert suggest_keys("presett", config_groups())[:2] == ["preset", "preset_task"]


@pytest.mark.parametrize("group,typo,best", [("algo", "mdgsp", "mdgps"), ("task", "planer3", "planar3"),
                                             ("dynamics", "fited", "fitted"), ("preset", "papr", "paper")])
def test_nearest_group_option(group, typo, best):
    assert suggest_options(group, typo)[0] == best


def test_nothing_close_suggests_nothing():
    assert suggest_keys("zzqqxx") == []
    assert suggest_keys("task.cost.zzqqxx") == []
    assert suggest_options("algo", "zzqqxx") == []


def test_valid_keys_have_no_suggestion():
    assert suggest_keys("iterations") == [] and suggest_keys("task.cost.w4") == []


def test_every_schema_field_is_known():
    for key in flatten(asdict(Config())):
        assert find_unknown_key(key) is None, key


@pytest.mark.parametrize("task", ["planar3", "arm7", "planar3_heldout"])
def test_every_key_of_the_composed_config_is_known(task):
    """The check never refuses a key that Hydra's composed config has."""
    cfg = compose_dict([f"task={task}", "preset=paper"])
    for key in flatten(OmegaConf.to_container(cfg)):
        assert find_unknown_key(key) is None, key


@pytest.mark.parametrize("overrides", [
    ["iterations=5", "algo.base_kl_step=0.3", "task.cost.w4=1", "dynamics.fit_state=full", "resume=null"],
    ["algo=mdgps", "task=arm7", "dynamics=analytic", "preset=paper", "preset_task=paper_planar3"],
    ["algo=mdgps,dmdgps", "seed=0,1", "algo.drop_worst=range(1,3)", "algo=glob(*)"],  # sweeps
    ["task.train.0.q0=[-90,20,3]", "task.cost.g_weights.1=2", "task.train=[]", "task.cost={w4:10}"],
    ["device='cpu'", "algo='mdgps'", 'task="arm7"'],  # quoted values
])
def test_valid_overrides_pass(overrides):
    check_overrides(overrides)


@pytest.mark.parametrize("override", [
    "+new_key=1", "++iteratons=5", "+algo.new=1", "~algo.chi", "~no_such_key",
    "hydra.run.dir=/tmp/x", "hydra.job.chdir=true", "hydra/launcher=joblib", "hydra.launcher.n_jobs=2",
    "iterations=[1,",  # a syntax error: Hydra's own message points at it
])
def test_additions_deletions_hydra_and_unparsable_overrides_are_left_to_hydra(override):
    check_overrides([override])


@pytest.mark.parametrize("override,message", [
    ("iteratons=5", "config error: iteratons: no such field; did you mean 'iterations'?"),
    ("algo.base_kl_stp=0.3", "config error: algo.base_kl_stp: no such field; did you mean 'algo.base_kl_step'?"),
    ("task=planer3", "config error: task=planer3: no such option in config group 'task'; did you mean "
                     "'planar3'? (options: arm7, planar3, planar3_authors, planar3_heldout)"),
])
def test_check_overrides_message(override, message):
    with pytest.raises(ConfigError) as e:
        check_overrides(["seed=1", override])
    assert str(e.value) == message


@pytest.mark.parametrize("override,needles", [
    ("algo=mdgps,mdgsp", ["algo=mdgsp", "did you mean 'mdgps'"]),  # each option of a sweep
    ("algo=choice(mdgps,zzqqxx)", ["algo=zzqqxx", "options: bmdgps, dmdgps, gmdgps, mdgps"]),
    ("task.cost.zzqqxx=1", ["task.cost.zzqqxx", "task.cost has: kind, w1"]),
    ("zzqqxx=1", ["zzqqxx", "top-level keys are: task, algo"]),
])
def test_no_close_match_lists_what_exists(override, needles):
    with pytest.raises(ConfigError) as e:
        check_overrides([override])
    assert "\n" not in str(e.value) and all(n in str(e.value) for n in needles), str(e.value)


@pytest.mark.parametrize("argv,checked", [
    (["--multirun", "algo=mdgps,dmdgps", "seed=0,1"], ["algo=mdgps,dmdgps", "seed=0,1"]),
    (["--cfg", "job", "iteratons=5"], ["iteratons=5"]),
    (["--help", "iteratons=5"], ["iteratons=5"]),
    (["-sc", "query=bash"], None),  # shell completion: partial words
    (["--config-dir", "/tmp", "iteratons=5"], None),  # groups from elsewhere
    (["hydra.searchpath=[file:///tmp]", "iteratons=5"], None),
    (["--version"], None),
    (["--no-such-flag"], None),  # Hydra refuses it with its usage
])
def test_which_command_lines_are_checked(argv, checked):
    from dgps.train import _overrides_to_check

    assert _overrides_to_check(argv) == checked


def _train(tmp_path, *args, **env):
    return subprocess.run([sys.executable, "-m", "dgps.train", *args, f"hydra.run.dir={tmp_path}/run",
                           f"hydra.sweep.dir={tmp_path}/multirun"],
                          capture_output=True, text=True, cwd=ROOT, env=dict(os.environ, **env), timeout=300)


@pytest.mark.parametrize("args,hint", [
    (["iteratons=5"], "did you mean 'iterations'?"),
    (["--multirun", "algo=mdgps,mdgsp", "seed=0,1"], "did you mean 'mdgps'"),
])
@pytest.mark.parametrize("full_error", ["0", "1"])
def test_cli_typo_one_line_exit_2_no_run_dir(tmp_path, args, hint, full_error):
    p = _train(tmp_path, *args, HYDRA_FULL_ERROR=full_error)
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("config error: ") and hint in lines[0], p.stderr
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "run").exists() and not (tmp_path / "multirun").exists()


def test_cli_help_still_works(tmp_path):
    p = _train(tmp_path, "--help", "algo=mdgps")
    assert p.returncode == 0, p.stderr
    assert "== Config ==" in p.stdout and "name: mdgps" in p.stdout
