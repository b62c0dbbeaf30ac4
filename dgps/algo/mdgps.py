"""Dualist GPS, Algorithm 1 of the paper: the components (`build`), the sampling helpers and the
algorithm, one loop body `iteration` whose steps are named functions:

    1: initialize p_i                                   `initial_state`  (PD-style TVLG)
    2: for iteration k = 1..K:                          `dgps.run.runner.run` (checkpoints, metrics.csv, signals)
    3:   run p_i to collect samples D_i                 `collect`        (batched Warp rollouts, seeded noise)
    4:   fit linear-Gaussian dynamics to D_i            `collect`        (fitted: GMM+NIW; analytic: Warp autodiff)
    5:   fit the linearized global policy pbar_i        `fit_pbar`       (regression or autograd Jacobian)
    6:   update g_i and b_i from D_i                    `fit_good_bad`   (best / worst samples)
    7:   adjust eps                                     `adjust_step`    (MDGPS step-size rule)
    8:   optimize p_i under the dualist constraints     `solve_local`    (batched dual solver)
    9:   optimize pi_theta (eq. 13)                     `supervised_update` (supervised step)
   10:   evaluate pi_theta                              `sample_global`  (noise-free rollouts)

Steps 9-10 run through an execution strategy (`SerialExecution`, or `OverlappedExecution`:
iteration k+1's steps 3-4 beside them, from cfg.pipeline); the metrics row is
`dgps.algo.metrics.iteration_metrics`. MDGPS, B-MDGPS, D-MDGPS and "MDGPS no k/N worst" differ only in
which constraints step 8 uses and which samples step 9 sees; the exploration noise is identical
across variants. `run`, `checkpoint_state`, `restore_state` and the other runner names are
importable from here (they live in `dgps.run.runner`).
"""
from __future__ import annotations

import atexit
import concurrent.futures
import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import torch

from dgps.algo import good_bad
from dgps.run.accel import accel_for
from dgps.config import Config
from dgps.algo.dualist_bounds import BoundState, adapt_relative_bounds, dualist_bounds
from dgps.dynamics.analytic import AnalyticDynamics
from dgps.dynamics.fitted import FittedDynamics, fitted_config
from dgps.dynamics.joint_lift import JointSpaceFittedDynamics
from dgps.dynamics.numdiff import NumDiffDynamics
from dgps.run.finite import mean_expansion_over_usable
from dgps.algo.init_controller import init_pd_policy
from dgps.algo.interfaces import DynamicsModel, Task, WarpSimulator
from dgps.policy.linearize import linearize_policy
from dgps.lqg import LinearGaussianDynamics, LinearGaussianPolicy, QuadraticCost, dualist_update
from dgps.lqg.backends import expected_cost_backend, resolve_backend
from dgps.lqg.forward import laplace_expected_cost
from dgps.algo.metrics import iteration_metrics
from dgps.task.noise import exploration_noise
from dgps.policy.network import GlobalPolicy, clip_precision, closed_form_covariance, supervised_step, supervised_targets
from dgps.task.samples import SampleBatch
from dgps.task.sampling import Rollouts, linear_gaussian_offset
from dgps.algo.step_size import update_step_mult
from dgps.task.reaching import ReachingTask

log = logging.getLogger(__name__)


@dataclass
class PhaseTimer:
    """Seconds per phase. Phases in `background` ran in the pipeline thread beside the previous
    iteration's supervised step and evaluation: they are reported, but not part of `total()`
    (that iteration's `background_wait` is)."""

    seconds: dict[str, float] = field(default_factory=dict)
    background: set[str] = field(default_factory=set)

    @contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        yield
        self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0

    def total(self) -> float:
        """Seconds on the iteration's own critical path."""
        return sum(v for n, v in self.seconds.items() if n not in self.background)

    def for_iteration(self, k: int) -> "PhaseTimer":
        """A fresh timer for work done ahead for iteration k (hooks see k)."""
        return PhaseTimer()


# ----------------------------------------------------------------------------------------------
# components
# ----------------------------------------------------------------------------------------------
@dataclass
class Components:
    """Everything built once per run from the config (immutable models; learners keep state)."""

    cfg: Config
    robot: object  # robots.Robot
    task: Task  # dgps.task.reaching.ReachingTask
    sim: WarpSimulator  # physics.ArmDynamics
    dynamics_model: DynamicsModel  # by dynamics.kind: (JointSpace)FittedDynamics, AnalyticDynamics, NumDiffDynamics
    policy: torch.nn.Module  # the global policy pi_theta
    device: torch.device
    train_ids: torch.Tensor  # [M] condition indices of the training conditions
    test_ids: torch.Tensor  # [M_test]
    accel: object  # dgps.run.accel.Accel: the implementation of each accelerated piece (cfg.accel)


def build(cfg: Config) -> Components:
    from physics import ArmDynamics
    from robots import load_robot

    torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)
    accel = accel_for(cfg.accel)
    robot = load_robot(cfg.task.robot)
    task = ReachingTask.from_config(cfg.task, robot)
    sim = ArmDynamics(robot, cfg.task.dt, cfg.task.substeps, device=str(device), dtype=torch.float64)
    if accel.warp_fk:  # else pytorch-kinematics, the reference's (accel=none)
        task = task.with_fk(sim.ee_pose, sim.device)
    M, n = task.n_train, robot.n_joints
    train_ids = torch.arange(M)
    test_ids = torch.arange(M, len(task.conditions))
    d = cfg.dynamics
    if d.kind == "fitted":
        model = FittedDynamics(fitted_config(d, seed=cfg.seed))
        if d.fit_state == "joint":  # the task rows from the kinematics (dgps.dynamics.joint_lift)
            model = JointSpaceFittedDynamics(model, lambda q, qd, c: task.state_jacobian(q, qd, c), n,
                                             train_ids, task_floor=d.cov_floor)
    elif d.kind == "numdiff":
        model = NumDiffDynamics(sim, lambda q, qd, c: task.state_jacobian(q, qd, c), n, train_ids,
                                cov_floor=d.cov_floor, task_rows=d.analytic_task_rows, eps=d.numdiff_eps)
    else:
        model = AnalyticDynamics(sim, lambda q, qd, c: task.state_jacobian(q, qd, c), n, train_ids,
                                 cov_floor=d.cov_floor, task_rows=d.analytic_task_rows)
    if _pipelined(cfg, device) and cfg.iterations > 1 and cfg.supervised_worker and accel.supervised.uses_worker:
        supervised_worker(cfg.threads)  # the child imports torch while iteration 0 runs
    torch.manual_seed(cfg.seed)
    policy = GlobalPolicy(task.dX, task.dU, hidden=tuple(cfg.task.policy.hidden)).to(device)
    return Components(cfg, robot, task, sim, model, policy, device, train_ids, test_ids, accel)


# ----------------------------------------------------------------------------------------------
# sampling
# ----------------------------------------------------------------------------------------------
def _initial_joint_state(comp: Components, ids: torch.Tensor, n_per: int) -> tuple[torch.Tensor, torch.Tensor]:
    q0 = torch.stack([comp.task.conditions[i].q0 for i in ids.tolist()]).to(comp.device, torch.float64)
    q0 = q0.repeat_interleave(n_per, 0)
    return q0, torch.zeros_like(q0)


def sample_local(comp: Components, local: LinearGaussianPolicy, iteration: int) -> tuple[SampleBatch, Rollouts]:
    """N noisy rollouts of every local controller: samples [M, N, T, ...] and the joint states."""
    cfg = comp.cfg
    M, N, T, dU = local.M, cfg.samples, cfg.horizon, local.dU
    noise = exploration_noise(cfg.seed, iteration, comp.train_ids.tolist(), N, T, dU,
                              cfg.task.noise_smooth_sigma).to(comp.device)
    rep = lambda t: t.to(comp.device).repeat_interleave(N, 0)  # noqa: E731  [M, ...] -> [M*N, ...]
    offset = linear_gaussian_offset(rep(local.k), rep(local.chol), noise.reshape(M * N, T, dU))
    q0, qd0 = _initial_joint_state(comp, comp.train_ids, N)
    # cfg.accel.rollouts: one Warp launch for the horizon, or the step-by-step reference (dgps.task.rollouts)
    ro = comp.accel.rollouts.linear_gaussian(comp.sim, comp.task, comp.train_ids.repeat_interleave(N), q0, qd0,
                                             rep(local.K), offset)
    return _sample_batch(comp, ro, M, N, T, dU), ro


@torch.no_grad()
def noisy_policy_rollouts(comp: Components, ids: torch.Tensor, n: int, seed: int, stream: int) -> Rollouts:
    """n noisy rollouts of the global policy from each condition ids [C] (rows condition-major,
    [C * n]): u_t = mu_theta(x_t) + chol(Sigma_theta) noise_t, noise the smoothed exploration noise
    of (seed, stream, condition, sample) (`dgps.task.noise.exploration_noise`): a condition's noise does
    not depend on the other conditions."""
    cfg, T, dU = comp.cfg, comp.cfg.horizon, comp.task.dU
    noise = exploration_noise(seed, stream, ids.tolist(), n, T, dU, cfg.task.noise_smooth_sigma)
    noise = noise.to(comp.device, torch.float64).reshape(len(ids) * n, T, dU)
    noise = noise @ torch.linalg.cholesky(comp.policy.action_cov.to(noise)).mT  # [C*n, T, dU], N m
    net = comp.policy.rollout_fn()
    q0, qd0 = _initial_joint_state(comp, ids, n)
    return comp.accel.rollouts.controlled(comp.sim, comp.task, ids.repeat_interleave(n), q0, qd0, T,
                                          lambda t, x: net(x).to(torch.float64) + noise[:, t])


def sample_policy(comp: Components, iteration: int) -> tuple[SampleBatch, Rollouts]:
    """N noisy rollouts of the global policy from every training condition (`algo.sample_from=
    global`, on-policy MDGPS), with the same seeded exploration noise as `sample_local`;
    samples [M, N, T, ...] and the joint states."""
    cfg = comp.cfg
    M, N, T, dU = comp.task.n_train, cfg.samples, cfg.horizon, comp.task.dU
    ro = noisy_policy_rollouts(comp, comp.train_ids, N, cfg.seed, iteration)
    return _sample_batch(comp, ro, M, N, T, dU), ro


def _sample_batch(comp: Components, ro: Rollouts, M: int, N: int, T: int, dU: int) -> SampleBatch:
    x = ro.x.view(M, N, T, -1)
    u = ro.u.view(M, N, T, dU)
    if comp.cfg.task.sample_action == "applied":  # what the arm executed: the simulator clips to the limits
        lim = comp.robot.torque_limit.to(u)
        u = torch.clamp(u, -lim, lim)
    cost = comp.task.cost.evaluate_trajectory(x, u)
    valid = ro.finite.view(M, N) & torch.isfinite(cost).all(-1)
    cost = torch.where(valid[..., None], cost, torch.zeros_like(cost))
    return SampleBatch(x, u, cost, valid)


@torch.no_grad()
def sample_global(comp: Components) -> tuple[Rollouts, torch.Tensor]:
    """Step 10: noise-free rollouts of pi_theta from every condition (train then test); final EE distance [C]."""
    ids = torch.arange(len(comp.task.conditions))
    q0, qd0 = _initial_joint_state(comp, ids, 1)
    ro = comp.accel.rollouts.network(comp.sim, comp.task, ids, q0, qd0, comp.cfg.horizon, comp.policy)
    return ro, final_distance(comp, ro, ids)


def final_distance(comp: Components, ro: Rollouts, ids: torch.Tensor) -> torch.Tensor:
    """End-effector position distance to the target [B] after the last step of rollouts `ro`
    of conditions ids [B] (NaN for a rollout that went non-finite)."""
    x_final = comp.task.state(ro.q[:, -1], ro.qd[:, -1], ids.to(comp.device))
    g = x_final[:, comp.task.layout.g_slice]
    npos = 2 if comp.task.planar else 3
    dist = g[:, :npos].norm(dim=-1)
    return torch.where(ro.finite, dist, torch.full_like(dist, float("nan")))


# ----------------------------------------------------------------------------------------------
# the algorithm
# ----------------------------------------------------------------------------------------------
@dataclass
class AlgoState:
    """What carries over between iterations (all checkpointed)."""

    iteration: int
    local: LinearGaussianPolicy  # p_i, [M, T, ...]
    step_mult: torch.Tensor  # [M]
    eta: torch.Tensor  # [M], warm start of the dual solver
    prev: dict | None = None  # last iteration's pbar, new p_i, dynamics and cost, for the step rule
    # steps 3-4 of this iteration, done ahead by the pipeline (not checkpointed: a resumed run
    # redoes them from `model_state`, the dynamics model's state before they ran)
    ahead: dict | None = None
    omega: torch.Tensor | None = None  # [M], last multipliers of good / bad: the dual's warm pair
    nu: torch.Tensor | None = None
    bounds: BoundState | None = None  # the adaptive dualist bounds' state (algo.dualist_bounds=adaptive)


def laplace_costs(*triples, block: int = 64, backend: str = "auto") -> list[torch.Tensor]:
    """Expected cost [M] of each (policy, dynamics, cost) triple, on the CPU (the step-size
    bookkeeping lives there on every device).

    backend "warp" (the default where Warp runs float64 on the device): each triple is one launch
    of the Warp forward-pass kernel (`dgps.lqg.fused.warp_expected_cost`). "torch": the triples' conditions
    are cut into pieces and packed into blocks of at most `block` conditions, one torch forward
    pass per block (its Python loop over t paid once per block; the state marginals alone are
    ~3 MB per condition, the joint [x; u] covariance is never formed).
    """
    dev = triples[0][0].K.device
    if resolve_backend(backend, triples[0][0].K) == "warp":
        warp_cost = expected_cost_backend("warp")
        return [warp_cost(pol.K, pol.k, pol.cov, dyn, cost).cpu() for pol, dyn, cost in triples]
    pieces = [(i, m0, min(m0 + block, pol.M)) for i, (pol, _, _) in enumerate(triples)
              for m0 in range(0, pol.M, block)]
    blocks, cur, size = [], [], 0
    for pc in pieces:
        if cur and size + pc[2] - pc[1] > block:
            blocks.append(cur)
            cur, size = [], 0
        cur.append(pc)
        size += pc[2] - pc[1]
    blocks.append(cur)
    out = []
    for blk in blocks:
        def cat(j, names):
            return [torch.cat([getattr(triples[i][j], n)[m0:m1].to(dev) for i, m0, m1 in blk])
                    for n in names]
        K, k, C = cat(0, ("K", "k", "cov"))
        dyn = LinearGaussianDynamics(*cat(1, ("F", "f", "cov", "x0_mean", "x0_cov")), validate=False)
        cost = QuadraticCost(*cat(2, ("L", "l", "c")), validate=False)
        out.append(laplace_expected_cost(K, k, C, dyn, cost).cpu())
    return list(torch.cat(out).split([pol.M for pol, _, _ in triples]))


def initial_state(comp: Components) -> AlgoState:
    cfg, task = comp.cfg, comp.task
    q0 = torch.stack([task.conditions[i].q0 for i in comp.train_ids.tolist()]).to(torch.float64)
    hold = comp.sim.bias(q0.to(comp.device), torch.zeros_like(q0).to(comp.device)).cpu()  # gravity at q0
    local = init_pd_policy(q0, cfg.horizon, task.dX, cfg.task.init.kp, cfg.task.init.kd,
                           cfg.task.init.variance, hold_torque=hold).to(comp.device)
    M = task.n_train
    bounds = None
    if cfg.algo.dualist_bounds == "adaptive":
        bounds = BoundState(torch.full((M,), cfg.algo.chi_rel, dtype=torch.float64),
                            torch.full((M,), cfg.algo.xi_rel, dtype=torch.float64))
    return AlgoState(0, local, torch.full((M,), cfg.algo.init_step_mult, dtype=torch.float64),
                     torch.ones(M, dtype=torch.float64), bounds=bounds)


def supervised_update(comp: Components, samples: SampleBatch, local: LinearGaussianPolicy,
                      optimizer: torch.optim.Optimizer, generator: torch.Generator, worker=None) -> float:
    """Step 9 (eq. 13): fit pi_theta to the local controllers at every kept sample state
    (the Adam loop in `worker`'s process if given: same numbers)."""
    pc = comp.cfg.task.policy
    limit = comp.robot.torque_limit if comp.cfg.algo.clip_targets else None
    x, mu, prec = supervised_targets(samples, local, drop_worst_k=comp.cfg.algo.drop_worst, action_limit=limit)
    losses = supervised_step(comp.policy, x, mu, clip_precision(prec, pc.precision_clip), iterations=pc.iterations,
                             batch_size=pc.batch_size,
                             lr=pc.lr, generator=generator, optimizer=optimizer, worker=worker,
                             trainer=comp.accel.supervised)
    comp.policy.action_cov.copy_(closed_form_covariance(prec, diagonal=True, min_var=pc.min_var)
                                .to(comp.policy.action_cov))
    return float(losses[-50:].mean()) if len(losses) else float("nan")


def iteration(comp: Components, st: AlgoState, optimizer, generator, timer: PhaseTimer,
              execution: "SerialExecution | None" = None) -> tuple[AlgoState, dict]:
    """One pass of Algorithm 1's loop body, steps 3-10 (docs/design.md section 2); returns the new
    state and {"metrics": the row of metrics.csv, "samples", "rollouts", "global_rollouts" (None
    without a global policy), "good_idx", "bad_idx"}. `execution` runs steps 9-10, with or without
    iteration k+1's steps 3-4 beside them (default: `execution_for(cfg)`, from cfg.pipeline)."""
    a, k = comp.cfg.algo, st.iteration
    execution = execution if execution is not None else execution_for(comp.cfg, comp.device)
    samples, ro, dyn, cost = collected_ahead(st, timer) or collect(comp, st.local, k, timer)  # steps 3-4
    if k == 0 and a.train_policy:  # catch pi_theta up to the initial controllers before linearizing it
        with timer("supervised"):
            supervised_update(comp, samples, st.local, optimizer, generator)
    with timer("pbar_fit"):  # step 5
        pbar = fit_pbar(comp, st, samples)
    with timer("good_bad"):  # step 6
        gb = fit_good_bad(comp, st, samples)
    with timer("step_size"):  # step 7
        step = adjust_step(comp, st, samples, gb, pbar, dyn, cost)
    with timer("dual_solve"):  # step 8
        sol = solve_local(comp, st, samples, gb, step, pbar, dyn, cost)

    def supervise_and_evaluate(worker):  # steps 9-10 (`worker`: the supervised step's child process, or None)
        if not a.train_policy:  # trajectory optimization: no global policy
            return float("nan"), None, None
        with timer("supervised"):  # step 9
            loss = supervised_update(comp, samples, sol.local, optimizer, generator, worker)
        with timer("evaluation"):  # step 10
            return (loss, *sample_global(comp))

    (sl_loss, gro, dist), ahead = execution.beside_next_collect(comp, sol.local, k, timer, supervise_and_evaluate)
    m = iteration_metrics(comp, k, samples, ro, step, sol, sl_loss, dist)
    new = AlgoState(k + 1, sol.local, step.step_mult, sol.eta, ahead=ahead, omega=sol.omega, nu=sol.nu,
                    prev={"pbar": pbar, "local": sol.local, "dyn": dyn, "cost": cost}, bounds=sol.bounds)
    return new, {"metrics": m, "samples": samples, "rollouts": ro, "global_rollouts": gro,
                 "good_idx": sol.good_bad.good_idx, "bad_idx": sol.good_bad.bad_idx}


# ----------------------------------------------------------------------------------------------
# the steps of `iteration`
# ----------------------------------------------------------------------------------------------
@dataclass
class GoodBad:
    """Step 6's result: g_i and b_i (LinearGaussianPolicy [M, T, ...], None where the variant does
    not use it) and the samples they were fitted to, good_idx [M, n_good] / bad_idx [M, n_bad]
    (None for a variant that uses neither)."""

    good: LinearGaussianPolicy | None = None
    bad: LinearGaussianPolicy | None = None
    good_idx: torch.Tensor | None = None
    bad_idx: torch.Tensor | None = None

    @property
    def used(self) -> bool:
        return self.good is not None or self.bad is not None


@dataclass
class StepSize:
    """Step 7's result, every tensor [M] on the CPU."""

    step_mult: torch.Tensor  # the MDGPS step multiplier
    eps: torch.Tensor  # KL bound to pbar_i: base_kl_step * step_mult * T
    bounds: BoundState | None  # the adaptive relative bounds, moved by the last update's effect
    cost_bad: torch.Tensor | None = None  # Laplace expected cost of b_i (of p_i without b), authors_scaled only
    cost_current: torch.Tensor | None = None  # Laplace expected cost of p_i, authors_scaled only


@dataclass
class LocalSolve:
    """Step 8's result."""

    local: LinearGaussianPolicy  # the new p_i [M, T, ...]; a condition whose update failed keeps its old one
    res: object  # the dual solver's result (dgps.lqg.dualist_update): multipliers, KLs, flags [M]
    ok: torch.Tensor  # [M] bool, the update succeeded
    chi: torch.Tensor | None  # [M] the bound on KL(p || g) (None without g)
    xi: torch.Tensor | None  # [M] the bound on KL(p || b) (None without b)
    good_bad: GoodBad  # g and b as the solve used them (re-centred with algo.good_bad_model=local)
    bounds: BoundState | None  # the adaptive bounds' state with this update's activity
    eta: torch.Tensor  # [M] CPU, the next warm starts: a failed update keeps the last multiplier
    omega: torch.Tensor
    nu: torch.Tensor


def collected_ahead(st: AlgoState, timer: PhaseTimer):
    """Steps 3-4 of this iteration if the pipeline ran them beside the previous iteration's steps
    9-10 (their phases join `timer` as background phases), else None."""
    if st.ahead is None:
        return None
    timer.seconds.update(st.ahead["seconds"])
    timer.background.update(st.ahead["seconds"])
    return tuple(st.ahead[n] for n in ("samples", "rollouts", "dynamics", "cost"))


def fit_pbar(comp: Components, st: AlgoState, samples: SampleBatch) -> LinearGaussianPolicy:
    """Step 5: pbar_i, the global policy linearized at the samples [M, T, ...] (section 3.9); with
    algo.kl_reference=previous (trajectory optimization) the trust region's centre is p_i itself."""
    a = comp.cfg.algo
    return linearize_policy(comp.policy, samples, method=a.pbar_method) if a.kl_reference == "pbar" else st.local


def fit_good_bad(comp: Components, st: AlgoState, samples: SampleBatch) -> GoodBad:
    """Step 6: g_i and b_i fitted to each condition's n_good best / n_bad worst usable samples
    (section 3.10), only for the variants that use them."""
    a = comp.cfg.algo
    if not (a.use_good or a.use_bad):
        return GoodBad()
    good_idx, bad_idx = good_bad.select_good_bad(samples.cost, a.n_good, a.n_bad, samples.usable())
    fit_one = lambda idx: good_bad.fit_good_bad(samples, idx, a.good_bad_model, a.good_bad_cov, st.local)  # noqa: E731
    return GoodBad(fit_one(good_idx) if a.use_good else None, fit_one(bad_idx) if a.use_bad else None,
                   good_idx, bad_idx)


def adjust_step(comp: Components, st: AlgoState, samples: SampleBatch, gb: GoodBad, pbar: LinearGaussianPolicy,
                dyn, cost) -> StepSize:
    """Step 7 (section 3.8): the step multiplier from last iteration's predicted against actual
    improvement (from iteration 1 on), eps_i = base_kl_step * step_mult_i * T, and what the
    dualist bounds chi_i / xi_i need (step 8 sets them: they may be relative to the plain step):
    the adaptive bounds moved by the last update's effect, the expected costs of authors_scaled.
    Every Laplace expected cost this step needs is batched in one `laplace_costs`."""
    a, T = comp.cfg.algo, comp.cfg.horizon
    adapt = a.dualist_bounds == "authors_scaled" and gb.used
    triples = {}
    if st.prev is not None:
        p = st.prev
        triples.update(prev_pbar=(p["pbar"], p["dyn"], p["cost"]),
                       prev_local=(p["local"], p["dyn"], p["cost"]), pbar=(pbar, dyn, cost))
    if adapt:
        triples["cur"] = (st.local, dyn, cost)
        if gb.bad is not None:
            triples["bad"] = (gb.bad, dyn, cost)
    lc = dict(zip(triples, laplace_costs(*triples.values(), backend=comp.accel.expected_cost))) if triples else {}
    step_mult = st.step_mult
    if st.prev is not None:
        step_mult, _, _ = update_step_mult(st.step_mult, lc["prev_pbar"], lc["prev_local"], lc["pbar"],
                                           a.min_step_mult, a.max_step_mult)
    bounds = st.bounds
    if bounds is not None and gb.used:  # adaptive: last update's effect
        bounds = adapt_relative_bounds(bounds, _mean_sample_cost(samples), a.adapt_factor, a.kl_tol)
    return StepSize(step_mult, a.base_kl_step * step_mult * T, bounds, lc.get("bad", lc.get("cur")), lc.get("cur"))


def solve_local(comp: Components, st: AlgoState, samples: SampleBatch, gb: GoodBad, step: StepSize,
                pbar: LinearGaussianPolicy, dyn, cost) -> LocalSolve:
    """Step 8 (sections 3.4-3.7): the new p_i [M, T, ...] from the batched dual solve under KL(p || pbar)
    <= eps and the dualist constraints. With relative bounds (algo.dualist_bounds=relative |
    adaptive) the plain MDGPS step is solved first: chi / xi are relative to where it ends (and
    with algo.good_bad_model=local g and b are re-centred on it). A condition whose update failed
    keeps its previous controller and its last multipliers (section 7.2)."""
    a, T, M = comp.cfg.algo, comp.cfg.horizon, comp.task.n_train
    reference = st.local
    if a.dualist_bounds in ("relative", "adaptive") and gb.used:
        # the bounds are relative to where the plain MDGPS step would end (dgps/algo/dualist_bounds.py)
        plain = dualist_update(dyn, cost, pbar, eps=step.eps, eta_init=st.eta, infeasible=a.dual_fallback,
                               kl_tol=a.kl_tol, backend=comp.accel.sweep)
        reference = _keep_failed(plain.policy, st.local, plain.ok if plain.ok is not None else ok_all(M))
        if a.good_bad_model == "local":  # g and b re-centred on that step instead of on p_i
            gb = GoodBad(None if gb.good is None else good_bad.recentred_local(samples, gb.good_idx, reference),
                         None if gb.bad is None else good_bad.recentred_local(samples, gb.bad_idx, reference),
                         gb.good_idx, gb.bad_idx)
    bounds = step.bounds
    chi, xi = dualist_bounds(
        a.dualist_bounds, T=T, chi=a.chi, xi=a.xi, reference=reference, dynamics=dyn, good=gb.good, bad=gb.bad,
        chi_rel=a.chi_rel if bounds is None else bounds.chi_rel,
        xi_rel=a.xi_rel if bounds is None else bounds.xi_rel, step_mult=step.step_mult,
        cost_bad=step.cost_bad, cost_current=step.cost_current)
    res = dualist_update(dyn, cost, pbar, gb.good, gb.bad, eps=step.eps, chi=chi, xi=xi, max_omega=a.max_omega,
                         max_nu=a.max_nu, eta_init=st.eta, infeasible=a.dual_fallback, kl_tol=a.kl_tol,
                         backend=comp.accel.sweep,
                         **({"omega_init": st.omega, "nu_init": st.nu} if a.warm_multipliers else {}))
    ok = res.ok if res.ok is not None else ok_all(M)
    if bounds is not None:  # what the adaptive rule judges at the next iteration
        bounds = BoundState(bounds.chi_rel, bounds.xi_rel, bounds.last_cost,
                            (res.omega.cpu() > 0) & ok.cpu(), (res.nu.cpu() > 0) & ok.cpu())

    def warm(solved, last):  # a failed update keeps the last multiplier (where there is one)
        return torch.where(ok.cpu(), solved.cpu(), solved.cpu() if last is None else last.cpu())

    return LocalSolve(_keep_failed(res.policy, st.local, ok), res, ok, chi, xi, gb, bounds,
                      warm(res.eta, st.eta), warm(res.omega, st.omega), warm(res.nu, st.nu))


# ----------------------------------------------------------------------------------------------
# how steps 9-10 run: alone, or beside the next iteration's steps 3-4
# ----------------------------------------------------------------------------------------------
class SerialExecution:
    """Steps 9-10 alone (pipeline=false, CUDA, on-policy samples, the last iteration)."""

    def beside_next_collect(self, comp: Components, new_local: LinearGaussianPolicy, k: int, timer: PhaseTimer,
                            steps_9_10):
        """Run steps_9_10(worker=None) for iteration k; returns (its result, None: nothing done ahead)."""
        return steps_9_10(None), None


class OverlappedExecution(SerialExecution):
    """Steps 9-10 of iteration k beside iteration k+1's steps 3-4 (`collect`) in the pipeline thread.

    Those need only the new p_i (seeded noise, the dynamics model's own state), and torch and Warp
    release the GIL in their kernels; the supervised step's Adam loop runs in a child process
    (cfg.supervised_worker), whose small ops would otherwise share the GIL with the thread. CPU only:
    Warp's scoped CUDA stream is per device, not per thread. The numbers are bitwise those of
    `SerialExecution`."""

    def beside_next_collect(self, comp: Components, new_local: LinearGaussianPolicy, k: int, timer: PhaseTimer,
                            steps_9_10):
        """Returns (steps_9_10(worker)'s result, AlgoState.ahead of iteration k+1 or None)."""
        cfg = comp.cfg
        if k + 1 >= cfg.iterations:
            return super().beside_next_collect(comp, new_local, k, timer, steps_9_10)
        model_state = comp.dynamics_model.state_dict()  # references: update() rebinds, never mutates
        bg_timer = timer.for_iteration(k + 1)
        pending = _pipeline_thread().submit(collect, comp, new_local, k + 1, bg_timer)
        worker = (supervised_worker(cfg.threads) if cfg.supervised_worker and cfg.algo.train_policy
                  and comp.accel.supervised.uses_worker else None)
        try:
            result = steps_9_10(worker)
        finally:
            with timer("background_wait"):
                concurrent.futures.wait([pending])  # never return while it still changes the model
        try:
            s1, ro1, dyn1, cost1 = pending.result()
            ahead = {"samples": s1, "rollouts": ro1, "dynamics": dyn1, "cost": cost1,
                     "seconds": dict(bg_timer.seconds), "model_state": model_state}
        except Exception as e:  # noqa: BLE001 - iteration k+1 redoes the work and raises it there,
            # after this iteration's checkpoint, exactly as with pipeline=false
            comp.dynamics_model.load_state_dict(model_state)
            log.info("pipeline: iteration %d's sampling/dynamics fit failed ahead (%s); redone in its turn", k + 1, e)
            ahead = None
        return result, ahead


def execution_for(cfg: Config, device: torch.device) -> SerialExecution:
    """`OverlappedExecution` where the loop may overlap iterations (`_pipelined`), else `SerialExecution`."""
    return OverlappedExecution() if _pipelined(cfg, device) else SerialExecution()


def ok_all(M: int) -> torch.Tensor:
    return torch.ones(M, dtype=torch.bool)


def _mean_sample_cost(samples: SampleBatch) -> torch.Tensor:
    """[M] mean total cost of each condition's usable samples (NaN where none is usable)."""
    total = samples.total_cost().to(torch.float64).cpu()
    usable = samples.usable().cpu()
    return torch.where(usable, total, torch.full_like(total, float("nan"))).nanmean(1)


def collect(comp: Components, local: LinearGaussianPolicy, k: int, timer: PhaseTimer):
    """Steps 3-4 of iteration k: samples (SampleBatch [M, N, T, ...]) of p_i (of pi_theta with
    algo.sample_from=global), their rollouts (Rollouts [M * N, ...]), the dynamics fitted to them
    (LinearGaussianDynamics [M, T, ...]) and the cost expansion averaged over the usable samples
    (QuadraticCost [M, T, ...])."""
    with timer("sampling"):  # step 3 (on-policy: the global policy once it has been trained)
        if comp.cfg.algo.sample_from == "global" and k > 0:
            samples, ro = sample_policy(comp, k)
        else:
            samples, ro = sample_local(comp, local, k)
    with timer("dynamics_fit"):  # step 4
        dyn = comp.dynamics_model.update(samples)
    with timer("cost_expansion"):
        cost = mean_expansion_over_usable(comp.task.cost, samples)
    return samples, ro, dyn, cost


_PIPELINE: concurrent.futures.ThreadPoolExecutor | None = None


def _pipelined(cfg: Config, device: torch.device) -> bool:
    """Whether the loop overlaps iterations (`pipeline`; CPU only, see `iteration`)."""
    # on-policy samples need the network of step 9, so nothing can run beside it
    return cfg.pipeline and device.type == "cpu" and cfg.algo.sample_from == "local"


def _pipeline_thread() -> concurrent.futures.ThreadPoolExecutor:
    global _PIPELINE
    if _PIPELINE is None:
        _PIPELINE = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="dgps-pipeline")
    return _PIPELINE


_WORKER = None


def supervised_worker(threads: int):
    """The process-wide `SupervisedWorker` (started on first use, or early by `build`; replaced
    if the thread count changes; closed when this process exits)."""
    global _WORKER
    from dgps.policy.worker import SupervisedWorker  # local: only with the pipeline; its name is this function's

    if _WORKER is None or _WORKER.threads != threads:
        if _WORKER is not None:
            _WORKER.close()
        _WORKER = SupervisedWorker(threads)
        atexit.register(_WORKER.close)
    return _WORKER


def _keep_failed(new: LinearGaussianPolicy, old: LinearGaussianPolicy, ok: torch.Tensor) -> LinearGaussianPolicy:
    """Conditions whose update failed keep their previous controller (recorded in the metrics)."""
    if bool(ok.all()):
        return new
    sel = ok.to(new.K.device)
    pick = lambda a, b: torch.where(sel.view(-1, *([1] * (a.dim() - 1))), a, b.to(a))  # noqa: E731
    return LinearGaussianPolicy(pick(new.K, old.K), pick(new.k, old.k), pick(new.cov, old.cov))


# the runner's names, importable from here as before (`from dgps.algo.mdgps import run`); dgps.run.runner
# imports this module, so they resolve on first use
_RUNNER_NAMES = frozenset({
    "run", "RunRows", "RunObserver", "checkpoint_state", "restore_state", "CHECKPOINT_FORMAT", "_lg_dict", "_lg_obj",
    "_to", "arm_points", "_config_dict", "_check_resumable", "load_for_resume", "_recording_path", "_ObservedTimer",
    "_report_exclusions", "_StopFlag", "_progress", "_fmt"})


def __getattr__(name: str):
    if name in _RUNNER_NAMES:
        import dgps.run.runner  # local: dgps.run.runner imports this module (cycle)

        return getattr(dgps.run.runner, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
