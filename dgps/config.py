"""Typed configuration: the schema Hydra's YAML (conf/) is merged into, and its validation.

OmegaConf checks types against these dataclasses; `validate` checks ranges and relations, then
`validate_task` loads the robot and checks the task against it (planar or spatial features, the
conditions' lengths, the cost's per-feature weights, joint limits, reach, an obstacle already
overlapping the arm). These two are the only validation of a config: `dgps.task.reaching` and
`dgps.task.cost` take the typed `TaskConfig` / `CostConfig` as validated here. Every failure
raises `ConfigError` with one line naming the field, the value and what is allowed.
`resume_config` rebuilds the config of a run being resumed (its checkpointed config, with only
RUN_CONTROL_FIELDS taken from the new one). The command line's keys are checked against this
schema by `dgps.run.cli_keys`.

One source of values: conf/'s YAML sets every field; the dataclasses here hold only the types
(every leaf field is `MISSING`, so a value conf/ forgot is an error, never a silent second
default). Code outside a Hydra app (tests, tools, benchmarks) gets its config from the YAML with
`compose(overrides)` (a task's: `compose(["task=arm7"]).task`); tests/test_config.py fails if a
field gets a Python default that the YAML also sets.

Layering: this module is the bottom of dgps; it imports nothing of dgps. `validate_task` imports
the robot registry (`robots`) and the distance (`physics.distance`) where it needs them, which
import nothing of dgps either (tests/test_import_cycles.py).
"""
from __future__ import annotations

import dataclasses
import functools
import math
import typing
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Iterable, Optional

from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException


class ConfigError(ValueError):
    """A user error in the configuration; printed as one line, no traceback."""


@dataclass
class ConditionConfig:
    q0: list[float] = MISSING  # initial joints, degrees
    target: list[float] = MISSING  # planar: x, y, yaw deg; spatial: x, y, z, roll, pitch, yaw deg
    obstacle: list[float] = MISSING  # planar: x, y; spatial: x, y, z (cylinder centre)


@dataclass
class CostConfig:
    kind: str = MISSING  # "sqrt" (planar, eq. 14) or "lorentzian" (arm7)
    # the values: conf/task/*.yaml (planar3's w4 1000, the paper's 10: preset=paper)
    w1: float = MISSING
    w2: float = MISSING
    w3: float = MISSING
    w4: float = MISSING
    w5: float = MISSING
    w6: float = MISSING
    w7: float = MISSING
    gamma1: float = MISSING
    gamma2: float = MISSING
    d_safe: float = MISSING
    w7_final: float = MISSING  # control cost at the final step (the paper has none)
    g_weights: Optional[list[float]] = MISSING  # per-component weights of |g|^2 (None: all 1)
    hinge_length: Optional[float] = MISSING  # hinge Gauss-Newton curvature length (None: d_safe; 0: none)
    curvature: str = MISSING  # "auto" | "exact" | "psd" | "majorize" (see dgps.task.cost)
    distance: str = MISSING  # "analytic" | "fcl" signed distance in the cost
    # the target term (dgps.task.cost): "rho" (eq. 14: w rho(gamma + |g|^2) + w' |g|^2, with kind,
    # w1/w2/w4/w5, gamma1/2, g_weights) or "l1l2" (the authors' evall1l2term, the fields below)
    target_kind: str = MISSING
    l1: float = MISSING  # l1l2: weight of the root l1 sqrt(alpha + sum_k (wp_k g_k)^2)
    l2: float = MISSING  # l1l2: weight of the quadratic 0.5 l2 sum_k wp_k g_k^2 (wp linear here)
    l1l2_alpha: float = MISSING  # l1l2: the constant inside the root (unscaled by wp)
    l1l2_weights: Optional[list[float]] = MISSING  # l1l2: wp per g component (None: all 1)
    l1l2_stage_weight: float = MISSING  # l1l2: the term's weight at every step, T-1 included
    l1l2_final_weight: float = MISSING  # l1l2: added at T-1 (l1 sqrt(alpha) times it at t < T-1)
    # the safe-distance term: "signed_distance" (max(d_safe - d(o), 0), d to the obstacle's surface)
    # or "per_axis" (the authors': sum over x, y of per_axis_slope max(0, per_axis_distance - |o_i|)
    # about the obstacle's centre, no curvature); weights w6 (stage) and w3 (final step) either way
    safe_kind: str = MISSING
    per_axis_distance: float = MISSING  # per_axis: the half-width s (m) of each axis' band
    per_axis_slope: float = MISSING  # per_axis: the hinge's slope inside a band (the authors' inside_cost)
    # the authors' value quirk: each step's safe-cost value takes the final weight w3 (their final
    # term's value added at every step), while its gradient keeps w6 (w3 at T-1 only)
    safe_value_every_step: bool = MISSING


@dataclass
class PolicyConfig:
    hidden: list[int] = MISSING
    iterations: int = MISSING  # Adam steps per supervised step
    batch_size: int = MISSING
    lr: float = MISSING
    # floor on each diagonal entry of Sigma_theta (the network's action covariance, N^2 m^2): the
    # closed-form fit (mean local precision)^-1 collapses as the local controllers converge, and
    # with it the KL trust region around pbar in torque space (0: none, the paper's)
    min_var: float = MISSING
    # cap on each sample's weight in the eq. 13 loss, as a multiple of the median: precisions
    # C_t^-1 whose trace exceeds precision_clip times the median trace over the training set are
    # scaled down to it (the loss only; Sigma_theta keeps the unclipped mean). Near a target the
    # Lorentzian cost's curvature (2 w / gamma) shrinks the local covariances by orders of
    # magnitude, so a few late steps would otherwise outweigh the rest (0: none, the paper's)
    precision_clip: float = MISSING
    # L2 penalty weight_decay * sum w^2 / 2 on every network parameter (weights and biases) added to
    # the eq. 13 mean loss, i.e. Adam's gradient + weight_decay * w (0: none)
    weight_decay: float = MISSING


@dataclass
class InitConfig:
    # the initial controller (dgps/algo/init_controller.py): "q0" u = kp (q0 - q) - kd qd + the
    # gravity torque at q0; "authors" their init_pd, u = K x + 2 K x0 with K x = -kp q - kd qd (set
    # point -2 q0, no gravity hold)
    setpoint: str = MISSING
    kp: float = MISSING  # PD gains of the initial controller (kd: on qd, absolute, not a multiple of kp)
    kd: float = MISSING
    variance: float = MISSING  # initial controller's action variance


@dataclass
class TaskConfig:
    name: str = MISSING
    robot: str = MISSING  # a robot of robots/urdf/ by name, or a path to a .urdf file
    # planar (x, y, yaw) or spatial (position, rotation) task features. None (conf/task's value)
    # decides from the robot: planar when every joint axis is along z (`planar_features`)
    planar: Optional[bool] = MISSING
    dt: float = MISSING
    substeps: int = MISSING
    obstacle_radius: float = MISSING
    obstacle_height: float = MISSING
    train: list[ConditionConfig] = MISSING
    test: list[ConditionConfig] = MISSING
    cost: CostConfig = field(default_factory=CostConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    init: InitConfig = field(default_factory=InitConfig)
    noise_smooth_sigma: float = MISSING
    # exploration noise variance s (dgps/task/noise.py): the smoothed noise scaled to variance s;
    # noise_renormalize: rescaled per trajectory and dimension to empirical variance exactly s
    noise_var_scale: float = MISSING
    noise_renormalize: bool = MISSING
    yaw: str = MISSING  # planar yaw features: "unwrapped" (continuous in q) or "wrapped" (cut at +-pi)
    # spatial tasks' rotation features: "log" (rotation vectors, 3 each; cut at angle pi, where the
    # axis flips) or "matrix" (the 9 entries of R - I each: continuous everywhere)
    rotation: str = MISSING
    # the action a sample records (dynamics fit, cost, good/bad fits): the torque the simulator
    # "applied" (clipped to the limits) or the one the controller "commanded"
    sample_action: str = MISSING


@dataclass
class AlgoConfig:
    name: str = MISSING
    use_good: bool = MISSING
    use_bad: bool = MISSING
    drop_worst: int = MISSING  # drop the k highest-cost samples per condition from the supervised step
    base_kl_step: float = MISSING  # eps per time step (times T and step_mult); the authors': 0.1 (preset=paper)
    chi: float = MISSING  # KL bound to the good distribution, per time step (times T)
    xi: float = MISSING  # KL lower bound to the bad distribution, per time step (times T)
    max_omega: float = MISSING
    max_nu: float = MISSING
    n_good: int = MISSING
    n_bad: int = MISSING
    good_bad_cov: float = MISSING  # the good/bad covariance (open_loop: c I) or its floor (samples)
    # how g and b are fitted (dgps/algo/good_bad.py fit_good_bad): "open_loop" (the authors': the
    # sample's actions, covariance good_bad_cov I), "samples" (residual covariance, floored),
    # "local_cov" (open loop with p_i's covariance) or "local" (p_i re-centred on the samples)
    good_bad_model: str = MISSING
    # how chi and xi are set each iteration (dgps/algo/dualist_bounds.py): "fixed" (chi T, xi T, the
    # authors'), "authors_scaled" (their scaling by step_mult and the b/p cost ratio), "relative"
    # (chi_rel KL(p_plain || g), xi_rel KL(p_plain || b), p_plain the MDGPS step) or "adaptive" (relative, factors adjusted by
    # the improvement each update brought)
    dualist_bounds: str = MISSING
    chi_rel: float = MISSING  # relative/adaptive: the update must end this fraction of the MDGPS step's KL to g
    xi_rel: float = MISSING   # relative/adaptive: and this multiple of its KL to b
    adapt_factor: float = MISSING  # adaptive: a bound's gap (1 - chi_rel, xi_rel - 1) widens or narrows by this
    init_step_mult: float = MISSING
    min_step_mult: float = MISSING
    max_step_mult: float = MISSING
    pbar_method: str = MISSING  # "jacobian" or "regression" (preset=paper)
    dual_fallback: str = MISSING  # infeasible bounds: "cap" (best dual within the caps) or "relax" (drop xi, then chi)
    warm_multipliers: bool = MISSING  # try last iteration's (omega, nu) first; kept only when KKT-certified
    # the trust region's centre: "pbar" (the linearized global policy, MDGPS) or "previous" (the
    # previous local controller: trajectory optimization, algo=trajopt)
    kl_reference: str = MISSING
    train_policy: bool = MISSING  # step 9 (false: no global policy, algo=trajopt)
    sample_from: str = MISSING  # step 3's samples: the local controllers (Algorithm 1) or the global policy (on-policy)
    clip_targets: bool = MISSING  # supervised targets clipped to the torque limits the simulator applies
    # the dual solver's relative tolerance on every KL bound (eps, chi, xi): a bound within it counts
    # as met, so relative bounds act only for chi_rel < 1 / (1 + kl_tol), xi_rel > 1 / (1 - kl_tol)
    kl_tol: float = MISSING
    # who weighs g and b in the augmented cost (dgps/lqg/sweep.py multiplier_roles): "paper" omega
    # -log g, -nu -log b over eta + omega - nu; "authors" their code's swap, nu -log g, -omega -log b
    # over eta + nu - omega (the dual updates keep omega with chi, nu with xi)
    multiplier_order: str = MISSING
    # which samples are g and b (dgps/algo/good_bad.py ranking_cost): "cost" the total cost,
    # "safety" the safe-distance cost alone (the total where it is 0 for every sample of a condition)
    rank_by: str = MISSING
    # the dual solver of step 8: "batched" (dgps/lqg/dual.py dualist_update) or "reference" (the
    # authors' eta bracketing then projected Adam, dgps/lqg/dual_reference.py authors_update)
    dual_solver: str = MISSING
    # the batched solver's step 2, the search over (omega, nu) (dgps/lqg/dual.py): "newton" (Newton
    # steps on the KKT conditions, the zoom for what they leave uncertified) or "zoom" (the grid alone)
    dual_search: str = MISSING
    # authors_scaled: the final clip of the xi multiplier clip(J(b) / J(p), 0.1, 10) to [min, max]
    min_bad_mult: float = MISSING
    max_bad_mult: float = MISSING
    # metrics.csv: the columns of the paper's iteration-3 mechanism (dgps/algo/metrics.py safety_metrics)
    safety_metrics: bool = MISSING


@dataclass
class DynamicsConfig:
    kind: str = MISSING  # "fitted" (GMM prior + NIW), "analytic" (Warp's exact Jacobians) or "numdiff" (central differences)
    n_clusters: int = MISSING
    max_buffer_samples: int = MISSING  # trajectories per condition kept for the GMM prior (GPS default)
    em_iters: int = MISSING
    prior_strength: float = MISSING
    cov_floor: float = MISSING
    analytic_task_rows: str = MISSING  # analytic F's task-space rows: "full" (d x'/d x) or "delta" (increments)
    # fitted: regress [q; qd] only and lift to the task state by the kinematics ("joint"), or
    # regress the whole task state ("full", the paper's; preset=paper)
    fit_state: str = MISSING
    # numdiff: the central-difference step of q, qd and tau (rad, rad/s, N m), float64 (dgps.dynamics.central_differences):
    # truncation error O(eps^2), round-off O(1e-16 / eps); 1e-6 balances the two (about 1e-10 relative)
    numdiff_eps: float = MISSING


@dataclass
class AccelConfig:
    """Which implementation of each accelerated piece runs (conf/accel/; dgps/run/accel.py): "none"
    every piece's torch reference, "cpu" the accelerated ones (the default), "gpu" those on
    device=cuda. The pieces can be chosen one by one too (accel.sweep=torch)."""
    name: str = MISSING
    sweep: str = MISSING  # the dual solver's sweep: "torch" (reference), "warp" (fused kernel, a thread
    # per candidate) or "warp_tiles" (fused kernel, a thread block per candidate: dgps/lqg/_sweep_tiles.py)
    expected_cost: str = MISSING  # the step-size rule's Laplace costs: "torch" or "warp"
    rollouts: str = MISSING  # "steps" (step by step, torch features and controller) or "kernels"
    supervised: str = MISSING  # the Adam loop: "plain" (opt.step() per minibatch), "packed" or
    # "graphed" (the packed loop replayed from a CUDA graph per chunk; device=cuda only)


@dataclass
class Config:
    task: TaskConfig = field(default_factory=TaskConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    accel: AccelConfig = field(default_factory=AccelConfig)
    seed: int = MISSING
    iterations: int = MISSING
    samples: int = MISSING  # per condition per iteration
    horizon: int = MISSING  # T
    device: str = MISSING
    record: bool = MISSING  # write rollouts.rrd
    spawn_viewer: bool = MISSING
    record_stride: int = MISSING  # record every k-th time step of each rollout
    figures: bool = MISSING
    progress: bool = MISSING
    checkpoint_every: int = MISSING
    threads: int = MISSING  # torch CPU threads: the solver's many small batched ops run best on one
    pipeline: bool = MISSING  # next iteration's sampling + dynamics fit beside this one's steps 9-10
    supervised_worker: bool = MISSING  # with the pipeline: step 9's Adam loop in a child process (no shared GIL)
    resume: Optional[str] = MISSING


# fields that may change when a run is resumed: they do not change the numbers of the run
# (accel, like device, picks implementations: the same numbers to rounding)
RUN_CONTROL_FIELDS = ("iterations", "device", "accel", "record", "spawn_viewer", "record_stride", "figures", "progress",
                      "checkpoint_every", "resume", "pipeline", "supervised_worker")

CONF_DIR = Path(__file__).resolve().parent.parent / "conf"


def compose_dict(overrides: Iterable[str] = (), config_name: str = "config") -> DictConfig:
    """conf/ composed by Hydra with `overrides` ('task=arm7', 'samples=3'), untyped; no run
    directory, no logging set-up. Inside a running Hydra app its own (already initialized) search
    path is used."""
    # local: hydra costs ~0.3 s to import, which importers of the schema alone (the CLI key check) need not pay
    from hydra import compose as hydra_compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    if GlobalHydra.instance().is_initialized():
        return hydra_compose(config_name=config_name, overrides=list(overrides))
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base=None):
        return hydra_compose(config_name=config_name, overrides=list(overrides))


def compose(overrides: Iterable[str] = (), check_task: bool = True) -> Config:
    """The typed, validated config conf/ composes with `overrides`: what `python -m dgps.train
    <overrides>` would run with, for tests and tools that build components without a Hydra app."""
    return to_typed(compose_dict(overrides), check_task=check_task)


def to_typed(cfg: DictConfig | dict, check_task: bool = True) -> Config:
    """Merge a composed config into the schema (type errors become ConfigError) and validate
    (check_task: also `validate_task`, which loads the robot)."""
    try:
        merged = OmegaConf.merge(OmegaConf.structured(Config), cfg)
        typed: Config = OmegaConf.to_object(merged)  # type: ignore[assignment]
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", None) or "?"
        msg = str(e).splitlines()[0]
        if "is not a valid bool" in msg:  # OmegaConf names the type, not the values it accepts
            msg += "; allowed: true, false" + (", null" if _field_is_optional(key) else "")
        raise ConfigError(f"config error: {key}: {msg}") from None
    validate(typed)
    if check_task:
        validate_task(typed)
    return typed


def _field_is_optional(key: str) -> bool:
    """Whether the schema field at the dotted `key` ('task.planar') accepts null."""
    cls: Any = Config
    for part in key.split("."):
        fields = {f.name: f for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else {}
        if part not in fields:
            return False
        cls = typing.get_type_hints(cls)[part]
    return type(None) in typing.get_args(cls)


def flatten(d: dict, prefix: str = "") -> dict[str, Any]:
    """{'a': {'b': 1}} -> {'a.b': 1} (lists are leaves)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, key + "."))
        else:
            out[key] = v
    return out


def resume_config(new: Config, saved: dict, explicit: Iterable[str] = ()) -> Config:
    """The config of a resumed run: the checkpoint's `saved` config (a dict, as `asdict(Config)`, of
    a checkpoint of this version's format: `dgps.run.checkpoint.load_for_resume`) with
    RUN_CONTROL_FIELDS from `new`. `explicit`: keys given on the command line ('samples', 'algo',
    'task.policy.lr', ...); one that would change any other field of the run is a ConfigError."""
    old_flat, new_flat = flatten(saved), flatten(asdict(new))
    merged = OmegaConf.merge(saved, {k: getattr(new, k) for k in RUN_CONTROL_FIELDS})
    for e in explicit:
        e = e.lstrip("+~")
        if e.split(".")[0] in RUN_CONTROL_FIELDS or e.startswith("hydra"):
            continue
        for k in sorted(new_flat):
            if (k == e or k.startswith(e + ".")) and new_flat[k] != old_flat.get(k):
                raise ConfigError(f"config error: {k} = {new_flat[k]!r}: this run was started with {k} = "
                                  f"{old_flat.get(k)!r}; a resumed run keeps its config (only "
                                  f"{', '.join(RUN_CONTROL_FIELDS[:-1])} may change)")
    return to_typed(merged)


def chi_rel_max(kl_tol: float) -> float:
    """The largest algo.chi_rel that can act under the dual solver's relative tolerance kl_tol:
    1 / (1 + kl_tol). The solver counts KL(p || g) <= chi (1 + kl_tol) as met, so a relative good
    bound binds only where chi_rel (1 + kl_tol) < 1 (dgps.algo.dualist_bounds)."""
    return 1.0 / (1.0 + kl_tol)


def xi_rel_min(kl_tol: float) -> float:
    """The smallest algo.xi_rel that can act under the solver's relative tolerance kl_tol:
    1 / (1 - kl_tol) (KL(p || b) >= xi (1 - kl_tol) counts as met)."""
    return 1.0 / (1.0 - kl_tol)


def _fail(name: str, value: Any, allowed: str) -> None:
    raise ConfigError(f"config error: {name} = {value!r}: {allowed}")


def _positive(name: str, v: float) -> None:
    if not (v > 0 and math.isfinite(v)):
        _fail(name, v, "must be finite and > 0")


def _nonneg(name: str, v: float) -> None:
    if not (v >= 0 and math.isfinite(v)):
        _fail(name, v, "must be finite and >= 0")


def _at_least(name: str, v: int, lo: int) -> None:
    if not v >= lo:
        _fail(name, v, f"must be >= {lo}")


def _choice(name: str, v: Any, allowed: tuple) -> None:
    if v not in allowed:
        _fail(name, v, "allowed: " + ", ".join(map(str, allowed)))


def validate(c: Config) -> None:
    """Ranges and relations of every field; the first violation raises ConfigError."""
    from robots import available_robots  # local: keep config importable without the robot registry

    t, a, d = c.task, c.algo, c.dynamics
    _at_least("iterations", c.iterations, 1)
    if c.samples < 2:
        _fail("samples", c.samples, "must be >= 2 (dynamics and good/bad fits need two samples)")
    _at_least("horizon", c.horizon, 2)
    _at_least("seed", c.seed, 0)
    _check_accel(c.accel, c.device)
    _check_device(c.device)
    _at_least("record_stride", c.record_stride, 1)
    _at_least("threads", c.threads, 1)
    _at_least("checkpoint_every", c.checkpoint_every, 1)
    robots = available_robots()
    if t.robot.endswith(".urdf") or "/" in t.robot:
        if not Path(t.robot).expanduser().is_file():
            _fail("task.robot", t.robot, "URDF file not found (give a registered robot or an existing .urdf path)")
    elif t.robot not in robots:
        _fail("task.robot", t.robot, f"allowed: {', '.join(robots)} or a path to a .urdf file")
    _positive("task.dt", t.dt)
    _at_least("task.substeps", t.substeps, 1)
    _positive("task.obstacle_radius", t.obstacle_radius)
    _positive("task.obstacle_height", t.obstacle_height)
    if len(t.train) < 1:
        _fail("task.train", len(t.train), "needs at least one training condition")
    _nonneg("task.noise_smooth_sigma", t.noise_smooth_sigma)
    _positive("task.noise_var_scale", t.noise_var_scale)
    _choice("task.cost.kind", t.cost.kind, ("sqrt", "lorentzian"))
    for w in ("w1", "w2", "w3", "w4", "w5", "w6", "w7"):
        _nonneg(f"task.cost.{w}", getattr(t.cost, w))
    _positive("task.cost.gamma1", t.cost.gamma1)
    _positive("task.cost.gamma2", t.cost.gamma2)
    _positive("task.cost.d_safe", t.cost.d_safe)
    _nonneg("task.cost.w7_final", t.cost.w7_final)
    if t.cost.g_weights is not None:
        if any(not (math.isfinite(w) and w >= 0) for w in t.cost.g_weights):
            _fail("task.cost.g_weights", t.cost.g_weights, "finite weights >= 0")
    if t.cost.hinge_length is not None:
        _nonneg("task.cost.hinge_length", t.cost.hinge_length)
    _choice("task.cost.curvature", t.cost.curvature, ("auto", "exact", "psd", "majorize"))
    _choice("task.cost.distance", t.cost.distance, ("analytic", "fcl"))
    _choice("task.cost.target_kind", t.cost.target_kind, ("rho", "l1l2"))
    for w in ("l1", "l2", "l1l2_stage_weight", "l1l2_final_weight"):
        _nonneg(f"task.cost.{w}", getattr(t.cost, w))
    _positive("task.cost.l1l2_alpha", t.cost.l1l2_alpha)  # > 0: the root stays differentiable at g = 0
    if t.cost.l1l2_weights is not None:
        if any(not (math.isfinite(w) and w >= 0) for w in t.cost.l1l2_weights):
            _fail("task.cost.l1l2_weights", t.cost.l1l2_weights, "finite weights >= 0")
    _choice("task.cost.safe_kind", t.cost.safe_kind, ("signed_distance", "per_axis"))
    _positive("task.cost.per_axis_distance", t.cost.per_axis_distance)
    _nonneg("task.cost.per_axis_slope", t.cost.per_axis_slope)
    if not t.policy.hidden or any(h < 1 for h in t.policy.hidden):
        _fail("task.policy.hidden", t.policy.hidden, "a non-empty list of positive layer widths")
    _at_least("task.policy.iterations", t.policy.iterations, 0)
    _at_least("task.policy.batch_size", t.policy.batch_size, 1)
    _positive("task.policy.lr", t.policy.lr)
    _nonneg("task.policy.min_var", t.policy.min_var)
    if t.policy.precision_clip != 0 and not t.policy.precision_clip >= 1:
        _fail("task.policy.precision_clip", t.policy.precision_clip,
              "must be 0 (none) or >= 1 (a multiple of the median precision trace)")
    _nonneg("task.policy.weight_decay", t.policy.weight_decay)
    _choice("task.init.setpoint", t.init.setpoint, ("q0", "authors"))
    _nonneg("task.init.kp", t.init.kp)
    _nonneg("task.init.kd", t.init.kd)
    _positive("task.init.variance", t.init.variance)
    _choice("algo.name", a.name, ("mdgps", "bmdgps", "dmdgps", "gmdgps", "mdgps_drop_worst", "trajopt"))
    _choice("algo.kl_reference", a.kl_reference, ("pbar", "previous"))
    _choice("algo.sample_from", a.sample_from, ("local", "global"))
    if a.sample_from == "global" and not a.train_policy:
        _fail("algo.sample_from", a.sample_from, "needs a global policy (algo.train_policy=true)")
    _choice("task.yaw", t.yaw, ("unwrapped", "wrapped"))
    _choice("task.rotation", t.rotation, ("log", "matrix"))
    _choice("task.sample_action", t.sample_action, ("applied", "commanded"))
    if not 0 <= a.drop_worst < c.samples:
        _fail("algo.drop_worst", a.drop_worst, f"must be in [0, samples-1] = [0, {c.samples - 1}]")
    _positive("algo.base_kl_step", a.base_kl_step)
    _nonneg("algo.chi", a.chi)
    _nonneg("algo.xi", a.xi)
    _nonneg("algo.max_omega", a.max_omega)
    _nonneg("algo.max_nu", a.max_nu)
    _at_least("algo.n_good", a.n_good, 1)
    _at_least("algo.n_bad", a.n_bad, 1)
    if (a.use_good or a.use_bad) and a.n_good * a.use_good + a.n_bad * a.use_bad > c.samples:
        _fail("algo.n_good + algo.n_bad", a.n_good + a.n_bad, f"must be <= samples = {c.samples}")
    _positive("algo.good_bad_cov", a.good_bad_cov)
    _choice("algo.good_bad_model", a.good_bad_model, ("open_loop", "samples", "local_cov", "local"))
    _choice("algo.dualist_bounds", a.dualist_bounds, ("fixed", "authors_scaled", "relative", "adaptive"))
    if not 0 < a.chi_rel <= 1:
        _fail("algo.chi_rel", a.chi_rel, "must be in (0, 1]")
    if not a.xi_rel >= 1:
        _fail("algo.xi_rel", a.xi_rel, "must be >= 1")
    if not 0 < a.kl_tol <= 0.5:
        _fail("algo.kl_tol", a.kl_tol, "must be in (0, 0.5]")
    if a.dualist_bounds in ("relative", "adaptive"):
        # within the solver's tolerance the plain MDGPS step already meets a relative bound
        if a.use_good and not a.chi_rel < chi_rel_max(a.kl_tol):
            _fail("algo.chi_rel", a.chi_rel, f"must be < {chi_rel_max(a.kl_tol):.4f} with algo.dualist_bounds="
                  f"{a.dualist_bounds} (1 / (1 + algo.kl_tol = {a.kl_tol:g}, the solver's KL tolerance): "
                  "closer to 1 the good constraint never acts)")
        if a.use_bad and not a.xi_rel > xi_rel_min(a.kl_tol):
            _fail("algo.xi_rel", a.xi_rel, f"must be > {xi_rel_min(a.kl_tol):.4f} with algo.dualist_bounds="
                  f"{a.dualist_bounds} (1 / (1 - algo.kl_tol = {a.kl_tol:g}, the solver's KL tolerance): "
                  "closer to 1 the bad constraint never acts)")
    if not a.adapt_factor > 1:
        _fail("algo.adapt_factor", a.adapt_factor, "must be > 1")
    _positive("algo.min_step_mult", a.min_step_mult)
    if a.max_step_mult < a.min_step_mult:
        _fail("algo.max_step_mult", a.max_step_mult, f"must be >= algo.min_step_mult = {a.min_step_mult}")
    if not a.min_step_mult <= a.init_step_mult <= a.max_step_mult:
        _fail("algo.init_step_mult", a.init_step_mult, f"must be in [{a.min_step_mult}, {a.max_step_mult}]")
    _choice("algo.dual_fallback", a.dual_fallback, ("cap", "relax"))
    _choice("algo.multiplier_order", a.multiplier_order, ("paper", "authors"))
    _choice("algo.rank_by", a.rank_by, ("cost", "safety"))
    _choice("algo.dual_solver", a.dual_solver, ("batched", "reference"))
    _choice("algo.dual_search", a.dual_search, ("newton", "zoom"))
    if a.dual_solver == "reference" and a.dual_fallback != "cap":
        _fail("algo.dual_solver", a.dual_solver, "needs algo.dual_fallback=cap (the authors' scheme ends at the "
              "penalty solution; it drops no constraint)")
    _positive("algo.min_bad_mult", a.min_bad_mult)
    if not (math.isfinite(a.max_bad_mult) and a.max_bad_mult >= a.min_bad_mult):
        _fail("algo.max_bad_mult", a.max_bad_mult, f"must be finite and >= algo.min_bad_mult = {a.min_bad_mult}")
    _choice("algo.pbar_method", a.pbar_method, ("regression", "jacobian"))
    _choice("dynamics.analytic_task_rows", d.analytic_task_rows, ("full", "delta"))
    _choice("dynamics.kind", d.kind, ("fitted", "analytic", "numdiff"))
    if not (math.isfinite(d.numdiff_eps) and 0 < d.numdiff_eps <= 1e-2):
        _fail("dynamics.numdiff_eps", d.numdiff_eps, "must be in (0, 1e-2] (a central-difference step; 1e-6 in float64)")
    _choice("dynamics.fit_state", d.fit_state, ("joint", "full"))
    _at_least("dynamics.n_clusters", d.n_clusters, 1)
    _at_least("dynamics.max_buffer_samples", d.max_buffer_samples, 1)
    _at_least("dynamics.em_iters", d.em_iters, 1)
    _positive("dynamics.prior_strength", d.prior_strength)
    _positive("dynamics.cov_floor", d.cov_floor)


ACCEL_NAMES = ("none", "cpu", "gpu")


def _check_accel(a: AccelConfig, dev: str) -> None:
    import torch

    _choice("accel.name", a.name, ACCEL_NAMES)
    _choice("accel.sweep", a.sweep, ("torch", "warp", "warp_tiles"))
    _choice("accel.expected_cost", a.expected_cost, ("torch", "warp"))
    _choice("accel.rollouts", a.rollouts, ("steps", "kernels"))
    _choice("accel.supervised", a.supervised, ("plain", "packed", "graphed"))
    if a.supervised == "graphed" and not dev.startswith("cuda"):
        _fail("accel.supervised", a.supervised, f"replays CUDA graphs: needs device=cuda or cuda:N, got device={dev}")
    if a.name == "gpu":
        if not torch.cuda.is_available():
            _fail("accel.name", a.name, "CUDA is not available on this machine; allowed here: none, cpu")
        if not dev.startswith("cuda"):
            _fail("accel.name", a.name, f"runs on the GPU: needs device=cuda or cuda:N, got device={dev}")


def _check_device(dev: str) -> None:
    import torch  # local: dgps.config loads without torch (the CLI checks its keys before any heavy import)

    if dev == "cpu":
        return
    if not (dev == "cuda" or (dev.startswith("cuda:") and dev[5:].isdigit())):
        _fail("device", dev, "allowed: cpu, cuda, cuda:N")
    if not torch.cuda.is_available():
        _fail("device", dev, "CUDA is not available on this machine; use device=cpu")
    idx = int(dev[5:]) if ":" in dev else 0
    if idx >= torch.cuda.device_count():
        _fail("device", dev, f"this machine has {torch.cuda.device_count()} CUDA device(s)")


@functools.lru_cache(maxsize=8)
def _robot(name: str, mtime: float):  # mtime: reload when the file changes
    from robots import load_robot

    return load_robot(name)


def _load_robot(name: str):
    from robots import resolve_urdf

    try:
        path = resolve_urdf(name)
        return _robot(name, path.stat().st_mtime)
    except Exception as e:  # noqa: BLE001 - any parse/build error of a robot file is a user error
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        _fail("task.robot", name, f"cannot be loaded: {msg}")


# ---------------------------------------------------------------------------- the task and its robot
# What the task's fields mean for a given robot. Here, below dgps.task, because `validate_task` needs
# it to judge the conditions as `dgps.task.reaching.ReachingTask.from_config` will read them; the
# task uses the same function. The robot's own geometry (robots.planar) answers the rest.
def planar_features(t: TaskConfig, robot: Any) -> bool:
    """Whether the task has planar features (x, y, yaw): task.planar, or where it is null (None),
    whether the robot moves in a horizontal plane. `validate_task` refuses true for a robot that
    does not (the planar features would drop its height and tilt)."""
    from robots.planar import moves_in_horizontal_plane  # local: robots loads torch

    return moves_in_horizontal_plane(robot) if t.planar is None else t.planar


def _pose_dim(planar: bool, rotation: str) -> int:
    """Pose features per g (and per o): planar x, y, yaw; spatial a position and a rotation vector
    (rotation=log) or the 9 entries of R - I (matrix), as `dgps.task.cost.StateLayout.pose_dim`."""
    return 3 if planar else 3 + (9 if rotation == "matrix" else 3)


def _check_lengths(name: str, cond: ConditionConfig, n: int, planar: bool) -> None:
    """A condition's q0 [n], target (planar: x, y, yaw; spatial: x, y, z, roll, pitch, yaw) and
    obstacle (planar: x, y; spatial: x, y, z) lengths."""
    if len(cond.q0) != n:
        _fail(f"{name}.q0", cond.q0, f"expected {n} joint angles (deg), got {len(cond.q0)}")
    if planar:
        if len(cond.target) != 3:
            _fail(f"{name}.target", cond.target, f"expected [x, y, yaw_deg], got {cond.target}")
        if len(cond.obstacle) != 2:
            _fail(f"{name}.obstacle", cond.obstacle, f"expected [x, y], got {cond.obstacle}")
    else:
        if len(cond.target) != 6:
            _fail(f"{name}.target", cond.target, f"expected [x, y, z, roll, pitch, yaw] (deg), got {cond.target}")
        if len(cond.obstacle) != 3:
            _fail(f"{name}.obstacle", cond.obstacle, f"expected [x, y, z], got {cond.obstacle}")


def validate_task(c: Config) -> None:
    """Checks that need the robot: finite condition values, planar or spatial features, the
    conditions' lengths, the cost's g_weights length, joint limits, reach, initial overlap. The
    task (`dgps.task.reaching.ReachingTask.from_config`) takes a config checked here as it is."""
    # local: torch and the Warp-backed distance only when a config is checked against its robot
    import torch

    from physics.distance import CylinderObstacle, signed_distance_links
    from robots.planar import moves_in_horizontal_plane, plane_height

    t = c.task
    robot = _load_robot(t.robot)
    conditions = [(split, i, cond) for split in ("train", "test") for i, cond in enumerate(getattr(t, split))]
    for split, i, cond in conditions:
        for f in ("q0", "target", "obstacle"):
            vals = getattr(cond, f)
            if any(not math.isfinite(v) for v in vals):
                _fail(f"task.{split}[{i}].{f}", vals, "values must be finite")
    if t.planar and not moves_in_horizontal_plane(robot):
        _fail("task.planar", t.planar, "the robot's end effector does not move in a horizontal plane (its joint "
              "axes are not all along z); use null (decide from the robot) or false")
    planar = planar_features(t, robot)
    n = robot.n_joints
    for split, i, cond in conditions:
        _check_lengths(f"task.{split}[{i}]", cond, n, planar)
    if planar and n != 3:
        _fail("task.robot", t.robot, f"a planar task needs 3 joints, got {n} (task.planar=false: spatial features)")
    p = _pose_dim(planar, t.rotation)
    if t.cost.g_weights is not None and len(t.cost.g_weights) != p:
        _fail("task.cost.g_weights", t.cost.g_weights, f"expected {p} values, got {len(t.cost.g_weights)}")
    if t.cost.l1l2_weights is not None and len(t.cost.l1l2_weights) != p:
        _fail("task.cost.l1l2_weights", t.cost.l1l2_weights, f"expected {p} values, got {len(t.cost.l1l2_weights)}")
    f64 = torch.float64
    lo, hi = (torch.as_tensor(v, dtype=f64) for v in (robot.joint_lower, robot.joint_upper))
    reach, base = _reach(robot)
    z = plane_height(robot) if planar else None
    for split, j, cond in conditions:
        name = f"task.{split}[{j}]"
        q0 = torch.tensor(cond.q0, dtype=f64) * (math.pi / 180)
        if bool(((q0 < lo - 1e-9) | (q0 > hi + 1e-9)).any()):
            _fail(f"{name}.q0", cond.q0,
                  f"outside the joint limits [{', '.join(f'{math.degrees(a):.1f}..{math.degrees(b):.1f}' for a, b in zip(lo.tolist(), hi.tolist()))}] deg")
        # positions in the base frame, as the task places them (planar: in the arm's plane)
        target = torch.tensor([*cond.target[:2], z] if planar else cond.target[:3], dtype=f64)
        dist = float((target - base).norm())
        if dist > reach:
            _fail(f"{name}.target", cond.target,
                  f"out of reach: {dist:.3f} m from the first joint, the arm reaches {reach:.3f} m")
        if robot.collision_shapes:
            centre = torch.tensor([*cond.obstacle, z] if planar else cond.obstacle, dtype=f64)
            ob = CylinderObstacle(centre.numpy(), t.obstacle_radius, t.obstacle_height)
            d = float(signed_distance_links(robot, q0[None], ob).min())
            if d <= 0:
                _fail(f"{name}.obstacle", cond.obstacle,
                      f"overlaps the arm at its initial joints q0 (signed distance {d:.3f} m); move it away")


def _reach(robot) -> tuple[float, Any]:
    """(Sum of the link lengths from the first joint to the end effector, the first joint's position)."""
    import numpy as np  # local: as in validate_task
    import torch

    offs = [np.linalg.norm(robot.joint_origin[i][:3, 3]) for i in range(1, robot.n_joints)]
    reach = float(sum(offs) + np.linalg.norm(robot.ee_offset[:3, 3]))
    base = torch.as_tensor(robot.joint_origin[0][:3, 3], dtype=torch.float64)
    return reach, base
