"""Bad configuration values fail fast with the field named (and, on the command line, no traceback)."""
import dataclasses
import os
import subprocess
import sys

import pytest
from omegaconf import MISSING, OmegaConf, open_dict

from dgps import config as schema
from dgps.config import Config, ConfigError, compose_dict, flatten, to_typed
from dgps.run.cli_keys import config_groups

def compose_cfg(overrides):
    return compose_dict(overrides)


@pytest.mark.parametrize("algo", ["mdgps", "bmdgps", "dmdgps", "mdgps_drop_worst"])
@pytest.mark.parametrize("task", ["planar3", "arm7"])
def test_shipped_configs_validate(algo, task):
    c = to_typed(compose_cfg([f"algo={algo}", f"task={task}"]))
    assert c.algo.name == algo and c.task.name == task


def _leaf_defaults(cls=Config, prefix=""):
    """Every schema field that holds a value of its own ('task.cost.w4' -> 1000.0): a default, or a
    default_factory that is not a nested section."""
    out = {}
    for f in dataclasses.fields(cls):
        key = prefix + f.name
        if f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
            if dataclasses.is_dataclass(value):
                out.update(_leaf_defaults(type(value), key + "."))
                continue
            out[key] = value
        elif f.default is not dataclasses.MISSING and f.default is not MISSING:
            out[key] = f.default
    return out


def _section_classes(cls=Config):
    yield cls
    for f in dataclasses.fields(cls):
        if f.default_factory is not dataclasses.MISSING and dataclasses.is_dataclass(f.default_factory):
            yield from _section_classes(f.default_factory)


def test_no_default_is_both_in_the_schema_and_in_the_yaml():
    """conf/ is the one source of values: a schema field with a Python default that the YAML also
    sets is a second copy, bound to drift (the schema holds types; its leaves are MISSING)."""
    own = _leaf_defaults()
    for task in config_groups()["task"]:
        composed = flatten(OmegaConf.to_container(compose_dict([f"task={task}"]), resolve=True))
        both = sorted(k for k in own if k in composed or any(c.startswith(k + ".") for c in composed))
        assert not both, f"task={task}: defaults in dgps/config.py and conf/: {both}"


def test_every_schema_leaf_is_missing_and_every_section_is_a_schema_class():
    assert _leaf_defaults() == {}
    for cls in _section_classes():
        assert cls.__module__ == "dgps.config", cls
    # one schema: the task and the cost take dgps.config's TaskConfig / CostConfig, defining no
    # config type (and no second set of values) of their own
    import inspect

    import dgps.task.cost
    import dgps.task.reaching

    for module in (dgps.task.cost, dgps.task.reaching):
        own = [n for n, obj in vars(module).items() if inspect.isclass(obj) and obj.__module__ == module.__name__
               and n.endswith("Config")]
        assert not own, (module.__name__, own)
    assert dgps.task.reaching.TaskConfig is schema.TaskConfig and dgps.task.cost.CostConfig is schema.CostConfig
    # the fitted model's own hyperparameters: those conf/ sets have no default there
    from dgps.dynamics.fitted import FittedDynamicsConfig

    assert not {"n_clusters", "max_buffer_samples", "em_iters", "strength", "reg"} & set(_leaf_defaults(FittedDynamicsConfig))


@pytest.mark.parametrize("overrides", [
    [], ["task=arm7"], ["task=planar3_heldout"], ["preset=paper"], ["task=arm7", "preset=paper"],
    ["dynamics=analytic"], ["dynamics=numdiff"], ["bounds=relative"], ["bounds=adaptive"], ["algo=trajopt"],
])
def test_composing_conf_gives_a_valid_config(overrides):
    c = schema.compose(overrides)
    assert isinstance(c, Config)
    # every leaf came from the YAML: no '???' left anywhere
    assert "???" not in {str(v) for v in flatten(dataclasses.asdict(c)).values()}
    assert compose_dict(overrides).dynamics.kind == c.dynamics.kind


def test_a_value_missing_from_the_yaml_is_an_error_not_a_silent_default():
    raw = compose_dict([])
    with open_dict(raw):
        del raw.algo["chi"]
    with pytest.raises(ConfigError, match="algo.chi"):
        to_typed(raw)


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
    ("dynamics.numdiff_eps=0", "dynamics.numdiff_eps"),
    ("dynamics.numdiff_eps=0.1", "dynamics.numdiff_eps"),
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
def test_the_task_is_built_from_the_yaml_values(task):
    """conf/task/*.yaml is the one place a task's values live: the ReachingTask built from the
    composed config holds them, converted (degrees to radians, the planar conditions in the arm's plane)."""
    import math

    import torch

    from dgps.task.reaching import ReachingTask

    c = to_typed(compose_cfg([f"task={task}"])).task
    ref = ReachingTask.from_config(c)
    assert ref.name == c.name and ref.robot.name == c.robot
    assert c.obstacle_radius == ref.obstacle_radius and c.obstacle_height == ref.obstacle_height
    assert ref.planar == (task == "planar3") and (ref.yaw, ref.rotation) == (c.yaw, c.rotation)
    for got, want in ((c.train, ref.train), (c.test, ref.test)):
        assert len(got) == len(want) >= 1
        for x, cond in zip(got, want):
            assert cond.q0.tolist() == (torch.tensor(x.q0, dtype=torch.float64) * (math.pi / 180)).tolist()
            n_pos = 2 if ref.planar else 3
            assert cond.target_position[:n_pos].tolist() == list(x.target[:n_pos])
            assert cond.obstacle_position[:n_pos].tolist() == list(x.obstacle[:n_pos])
    assert ref.cost.config is c.cost
    for w in ("kind", "w1", "w2", "w3", "w4", "w5", "w6", "w7", "gamma1", "gamma2", "d_safe"):
        assert getattr(ref.cost.config, w) == getattr(c.cost, w), w


@pytest.mark.parametrize("task,final", [("planar3", (1.0e4, 50.0, 2.0e6)), ("arm7", (300.0, 300.0, 500.0))])
def test_trajopt_weighs_the_final_step_as_a_stage_step_and_the_paper_preset_restores_it(task, final):
    c = to_typed(compose_dict([f"task={task}", "algo=trajopt"])).task.cost
    assert (c.w1, c.w2, c.w3) == (c.w4, c.w5, c.w6)
    assert (c.w1, c.w2, c.w3) != final
    mdgps = to_typed(compose_dict([f"task={task}", "algo=mdgps"])).task.cost
    assert (mdgps.w1, mdgps.w2, mdgps.w3) == final  # the other algorithms keep the task's final weights
    paper = to_typed(compose_dict([f"task={task}", "algo=trajopt", "preset=paper"])).task.cost
    assert (paper.w1, paper.w2, paper.w3) == final
    own = to_typed(compose_dict([f"task={task}", "algo=trajopt", "task.cost.w1=7.0"])).task.cost
    assert own.w1 == 7.0 and own.w2 == c.w5
