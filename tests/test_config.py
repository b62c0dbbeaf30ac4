"""Bad configuration values fail fast with the field named (and, on the command line, no traceback)."""
import os
import subprocess
import sys

import pytest
from hydra import compose, initialize_config_dir

from dgps.config import ConfigError, to_typed

CONF = os.path.join(os.path.dirname(__file__), "..", "conf")


def compose_cfg(overrides):
    with initialize_config_dir(config_dir=os.path.abspath(CONF), version_base=None):
        return compose(config_name="config", overrides=overrides)


@pytest.mark.parametrize("algo", ["mdgps", "bmdgps", "dmdgps", "mdgps_drop_worst"])
@pytest.mark.parametrize("task", ["planar3", "arm7"])
def test_shipped_configs_validate(algo, task):
    c = to_typed(compose_cfg([f"algo={algo}", f"task={task}"]))
    assert c.algo.name == algo and c.task.name == task


BAD = [
    ("samples=1", "samples"),
    ("iterations=0", "iterations"),
    ("horizon=1", "horizon"),
    ("seed=-1", "seed"),
    ("device=tpu", "device"),
    ("task.robot=nope", "task.robot"),
    ("task.dt=0", "task.dt"),
    ("task.substeps=0", "task.substeps"),
    ("task.cost.kind=cubic", "task.cost.kind"),
    ("task.cost.w3=-1", "task.cost.w3"),
    ("task.cost.gamma1=0", "task.cost.gamma1"),
    ("task.policy.hidden=[]", "task.policy.hidden"),
    ("task.policy.lr=0", "task.policy.lr"),
    ("task.init.variance=0", "task.init.variance"),
    ("algo.base_kl_step=0", "algo.base_kl_step"),
    ("algo.chi=-0.1", "algo.chi"),
    ("algo.max_nu=-2", "algo.max_nu"),
    ("algo.drop_worst=6", "algo.drop_worst"),
    ("algo.n_good=6", "algo.n_good + algo.n_bad"),
    ("algo.max_step_mult=0.1", "algo.max_step_mult"),
    ("algo.pbar_method=magic", "algo.pbar_method"),
    ("dynamics.kind=neural", "dynamics.kind"),
    ("dynamics.n_clusters=0", "dynamics.n_clusters"),
    ("samples=abc", "samples"),
    ("algo.use_good=maybe", "algo.use_good"),
]


@pytest.mark.parametrize("override,field", BAD)
def test_bad_values_name_the_field(override, field):
    with pytest.raises(ConfigError) as e:
        to_typed(compose_cfg([override]))
    assert field in str(e.value)


def test_cli_rejects_bad_value_without_traceback(tmp_path):
    env = dict(os.environ, HYDRA_FULL_ERROR="0")
    p = subprocess.run(
        [sys.executable, "-m", "dgps.train", "algo.chi=-1", f"hydra.run.dir={tmp_path}/run"],
        capture_output=True, text=True, env=env, timeout=300,
    )
    assert p.returncode == 2
    err = p.stderr.strip().splitlines()
    assert "algo.chi" in p.stderr and "Traceback" not in p.stderr and len(err) <= 2


@pytest.mark.parametrize("task", ["planar3", "arm7"])
def test_yaml_task_matches_the_task_module_defaults(task):
    """conf/task/*.yaml and dgps.task's programmatic defaults are two spellings of one task: keep them equal."""
    from dgps.task import arm7_task_config, planar3_task_config

    c = to_typed(compose_cfg([f"task={task}"])).task
    ref = planar3_task_config() if task == "planar3" else arm7_task_config()
    assert c.robot == ref.robot
    assert c.obstacle_radius == ref.obstacle_radius and c.obstacle_height == ref.obstacle_height
    for got, want in ((c.train, ref.train), (c.test, ref.test)):
        assert [(list(x.q0), list(x.target), list(x.obstacle)) for x in got] == \
               [(list(map(float, x.q0)), list(map(float, x.target)), list(map(float, x.obstacle))) for x in want]
    for w in ("kind", "w1", "w2", "w3", "w4", "w5", "w6", "w7", "gamma1", "gamma2", "d_safe"):
        assert getattr(c.cost, w) == getattr(ref.cost, w), w
