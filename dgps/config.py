"""Typed configuration: the schema Hydra's YAML (conf/) is merged into, and its validation.

OmegaConf checks types against these dataclasses; `validate` checks ranges and relations and
raises `ConfigError` with one line naming the field, the value and what is allowed.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException


class ConfigError(ValueError):
    """A user error in the configuration; printed as one line, no traceback."""


@dataclass
class ConditionConfig:
    q0: list[float] = field(default_factory=list)  # initial joints, degrees
    target: list[float] = field(default_factory=list)  # planar3: x, y, yaw deg; arm7: x, y, z, roll, pitch, yaw deg
    obstacle: list[float] = field(default_factory=list)  # planar3: x, y; arm7: x, y, z (cylinder centre)


@dataclass
class CostConfig:
    kind: str = "sqrt"  # "sqrt" (planar, eq. 14) or "lorentzian" (arm7)
    w1: float = 1.0e4
    w2: float = 50.0
    w3: float = 2.0e6
    w4: float = 10.0
    w5: float = 5.0e-2
    w6: float = 2.0e3
    w7: float = 1.0e-6
    gamma1: float = 1.0e-10
    gamma2: float = 1.0e-10
    d_safe: float = 0.15
    w7_final: float = 0.0  # control cost at the final step (the paper has none)
    g_weights: Optional[list[float]] = None  # per-component weights of |g|^2 (None: all 1)
    hinge_length: Optional[float] = None  # hinge Gauss-Newton curvature length (None: d_safe; 0: none)
    curvature: str = "auto"  # "auto" | "exact" | "psd" (see dgps.cost)
    distance: str = "analytic"  # "analytic" | "fcl" signed distance in the cost


@dataclass
class PolicyConfig:
    hidden: list[int] = field(default_factory=lambda: [40, 40])
    iterations: int = 5000  # Adam steps per supervised step
    batch_size: int = 128
    lr: float = 1.0e-3


@dataclass
class InitConfig:
    kp: float = 1.0  # PD gains of the initial controller (towards the initial joints)
    kd: float = 0.3
    variance: float = 1.0  # initial controller's action variance


@dataclass
class TaskConfig:
    name: str = "planar3"
    robot: str = "planar3"
    dt: float = 0.03
    substeps: int = 30
    obstacle_radius: float = 0.05
    obstacle_height: float = 0.4
    train: list[ConditionConfig] = field(default_factory=list)
    test: list[ConditionConfig] = field(default_factory=list)
    cost: CostConfig = field(default_factory=CostConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    init: InitConfig = field(default_factory=InitConfig)
    noise_smooth_sigma: float = 2.0


@dataclass
class AlgoConfig:
    name: str = "dmdgps"
    use_good: bool = True
    use_bad: bool = True
    drop_worst: int = 0  # drop the k highest-cost samples per condition from the supervised step
    base_kl_step: float = 0.1  # eps per time step (times T and step_mult)
    chi: float = 0.4  # KL bound to the good distribution, per time step (times T)
    xi: float = 60.0  # KL lower bound to the bad distribution, per time step (times T)
    max_omega: float = 0.1
    max_nu: float = 2.0
    n_good: int = 1
    n_bad: int = 1
    good_bad_cov: float = 0.03
    init_step_mult: float = 1.0
    min_step_mult: float = 0.5
    max_step_mult: float = 3.0
    adapt_dualist_bounds: bool = False
    pbar_method: str = "regression"  # or "jacobian"


@dataclass
class DynamicsConfig:
    kind: str = "fitted"  # "fitted" (GMM prior + NIW) or "analytic" (Warp autodiff)
    n_clusters: int = 20
    max_buffer_samples: int = 20  # trajectories per condition kept for the GMM prior (GPS default)
    em_iters: int = 100
    prior_strength: float = 1.0
    cov_floor: float = 1.0e-6


@dataclass
class Config:
    task: TaskConfig = field(default_factory=TaskConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    seed: int = 0
    iterations: int = 50
    samples: int = 6  # per condition per iteration
    horizon: int = 500  # T
    device: str = "cpu"
    record: bool = True  # write rollouts.rrd
    spawn_viewer: bool = False
    record_stride: int = 5  # record every k-th time step of each rollout
    figures: bool = True
    progress: bool = True
    checkpoint_every: int = 1
    resume: Optional[str] = None


def to_typed(cfg: DictConfig | dict) -> Config:
    """Merge a composed config into the schema (type errors become ConfigError) and validate."""
    try:
        merged = OmegaConf.merge(OmegaConf.structured(Config), cfg)
        typed: Config = OmegaConf.to_object(merged)  # type: ignore[assignment]
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", None) or "?"
        msg = str(e).splitlines()[0]
        raise ConfigError(f"config error: {key}: {msg}") from None
    validate(typed)
    return typed


def _fail(name: str, value: Any, allowed: str) -> None:
    raise ConfigError(f"config error: {name} = {value!r}: {allowed}")


def _positive(name: str, v: float) -> None:
    if not v > 0:
        _fail(name, v, "must be > 0")


def _nonneg(name: str, v: float) -> None:
    if not v >= 0:
        _fail(name, v, "must be >= 0")


def validate(c: Config) -> None:
    """Ranges and relations of every field; the first violation raises ConfigError."""
    from robots import available_robots  # local: keep config importable without the robot registry

    t, a, d = c.task, c.algo, c.dynamics
    if c.iterations < 1:
        _fail("iterations", c.iterations, "must be >= 1")
    if c.samples < 2:
        _fail("samples", c.samples, "must be >= 2 (dynamics and good/bad fits need two samples)")
    if c.horizon < 2:
        _fail("horizon", c.horizon, "must be >= 2")
    if c.seed < 0:
        _fail("seed", c.seed, "must be >= 0")
    if not (c.device == "cpu" or c.device == "cuda" or c.device.startswith("cuda:")):
        _fail("device", c.device, "allowed: cpu, cuda, cuda:N")
    if c.record_stride < 1:
        _fail("record_stride", c.record_stride, "must be >= 1")
    if c.checkpoint_every < 1:
        _fail("checkpoint_every", c.checkpoint_every, "must be >= 1")
    robots = available_robots()
    if t.robot not in robots:
        _fail("task.robot", t.robot, f"allowed: {', '.join(robots)}")
    _positive("task.dt", t.dt)
    if t.substeps < 1:
        _fail("task.substeps", t.substeps, "must be >= 1")
    _positive("task.obstacle_radius", t.obstacle_radius)
    _positive("task.obstacle_height", t.obstacle_height)
    if len(t.train) < 1:
        _fail("task.train", len(t.train), "needs at least one training condition")
    _nonneg("task.noise_smooth_sigma", t.noise_smooth_sigma)
    if t.cost.kind not in ("sqrt", "lorentzian"):
        _fail("task.cost.kind", t.cost.kind, "allowed: sqrt, lorentzian")
    for w in ("w1", "w2", "w3", "w4", "w5", "w6", "w7"):
        _nonneg(f"task.cost.{w}", getattr(t.cost, w))
    _positive("task.cost.gamma1", t.cost.gamma1)
    _positive("task.cost.gamma2", t.cost.gamma2)
    _positive("task.cost.d_safe", t.cost.d_safe)
    _nonneg("task.cost.w7_final", t.cost.w7_final)
    if t.cost.hinge_length is not None:
        _nonneg("task.cost.hinge_length", t.cost.hinge_length)
    if t.cost.curvature not in ("auto", "exact", "psd"):
        _fail("task.cost.curvature", t.cost.curvature, "allowed: auto, exact, psd")
    if t.cost.distance not in ("analytic", "fcl"):
        _fail("task.cost.distance", t.cost.distance, "allowed: analytic, fcl")
    if not t.policy.hidden or any(h < 1 for h in t.policy.hidden):
        _fail("task.policy.hidden", t.policy.hidden, "a non-empty list of positive layer widths")
    if t.policy.iterations < 0:
        _fail("task.policy.iterations", t.policy.iterations, "must be >= 0")
    if t.policy.batch_size < 1:
        _fail("task.policy.batch_size", t.policy.batch_size, "must be >= 1")
    _positive("task.policy.lr", t.policy.lr)
    _nonneg("task.init.kp", t.init.kp)
    _nonneg("task.init.kd", t.init.kd)
    _positive("task.init.variance", t.init.variance)
    if a.name not in ("mdgps", "bmdgps", "dmdgps", "mdgps_drop_worst"):
        _fail("algo.name", a.name, "allowed: mdgps, bmdgps, dmdgps, mdgps_drop_worst")
    if not 0 <= a.drop_worst < c.samples:
        _fail("algo.drop_worst", a.drop_worst, f"must be in [0, samples-1] = [0, {c.samples - 1}]")
    _positive("algo.base_kl_step", a.base_kl_step)
    _nonneg("algo.chi", a.chi)
    _nonneg("algo.xi", a.xi)
    _nonneg("algo.max_omega", a.max_omega)
    _nonneg("algo.max_nu", a.max_nu)
    if a.n_good < 1 or a.n_bad < 1:
        _fail("algo.n_good/n_bad", (a.n_good, a.n_bad), "must be >= 1")
    if (a.use_good or a.use_bad) and a.n_good * a.use_good + a.n_bad * a.use_bad > c.samples:
        _fail("algo.n_good + algo.n_bad", a.n_good + a.n_bad, f"must be <= samples = {c.samples}")
    _positive("algo.good_bad_cov", a.good_bad_cov)
    _positive("algo.min_step_mult", a.min_step_mult)
    if a.max_step_mult < a.min_step_mult:
        _fail("algo.max_step_mult", a.max_step_mult, f"must be >= algo.min_step_mult = {a.min_step_mult}")
    if not a.min_step_mult <= a.init_step_mult <= a.max_step_mult:
        _fail("algo.init_step_mult", a.init_step_mult, f"must be in [{a.min_step_mult}, {a.max_step_mult}]")
    if a.pbar_method not in ("regression", "jacobian"):
        _fail("algo.pbar_method", a.pbar_method, "allowed: regression, jacobian")
    if d.kind not in ("fitted", "analytic"):
        _fail("dynamics.kind", d.kind, "allowed: fitted, analytic")
    if d.n_clusters < 1:
        _fail("dynamics.n_clusters", d.n_clusters, "must be >= 1")
    if d.max_buffer_samples < 1:
        _fail("dynamics.max_buffer_samples", d.max_buffer_samples, "must be >= 1")
    if d.em_iters < 1:
        _fail("dynamics.em_iters", d.em_iters, "must be >= 1")
    _positive("dynamics.prior_strength", d.prior_strength)
    _positive("dynamics.cov_floor", d.cov_floor)
