"""Dualist GPS (Algorithm 1 of the paper), one readable function: `run`.

    1: initialize p_i                                   (PD-style TVLG)
    2: for iteration k = 1..K:
    3:   run p_i to collect samples D_i                 (batched Warp rollouts, seeded noise)
    4:   fit linear-Gaussian dynamics to D_i            (fitted: GMM+NIW; analytic: Warp autodiff)
    5:   fit the linearized global policy pbar_i        (regression or autograd Jacobian)
    6:   update g_i and b_i from D_i                    (best / worst samples)
    7:   adjust eps                                      (MDGPS step-size rule)
    8:   optimize p_i under the dualist constraints     (batched dual solver)
    9:   optimize pi_theta (eq. 13)                     (supervised step)

MDGPS, B-MDGPS, D-MDGPS and "MDGPS no k/N worst" differ only in which constraints step 8 uses and
which samples step 9 sees; the exploration noise is identical across variants.
"""
from __future__ import annotations

import atexit
import concurrent.futures
import contextlib
import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from dgps.config import Config
from dgps.console import folded_warnings
from dgps.guards import mean_expansion_over_usable
from dgps.lqg import LinearGaussianPolicy, dualist_update
from dgps.noise import exploration_noise
from dgps.policy import make_optimizer
from dgps.samples import SampleBatch
from dgps.sampling import (Rollouts, linear_gaussian_offset, simulate_features, simulate_linear_gaussian,
                           simulate_mlp)
from dgps.dualist_bounds import BoundState, adapt_relative_bounds, constraint_activity, dualist_bounds
from dgps.step_size import update_step_mult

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
    robot: object
    task: object  # dgps.task.ReachingTask
    sim: object  # physics.ArmDynamics
    dynamics_model: object  # FittedDynamics | AnalyticDynamics
    policy: torch.nn.Module  # the global policy pi_theta
    device: torch.device
    train_ids: torch.Tensor  # [M] condition indices of the training conditions
    test_ids: torch.Tensor  # [M_test]


def build(cfg: Config) -> Components:
    from dgps.dynamics_analytic import AnalyticDynamics
    from dgps.dynamics_fit import FittedDynamics, FittedDynamicsConfig
    from dgps.policy import GlobalPolicy
    from dgps.task import ReachingTask
    from physics import ArmDynamics
    from robots import load_robot

    torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)
    robot = load_robot(cfg.task.robot)
    task = ReachingTask.from_config(cfg.task, robot)
    sim = ArmDynamics(robot, cfg.task.dt, cfg.task.substeps, device=str(device), dtype=torch.float64)
    task = task.with_fk(sim.ee_pose, sim.device)
    M, n = task.n_train, robot.n_joints
    train_ids = torch.arange(M)
    test_ids = torch.arange(M, len(task.conditions))
    d = cfg.dynamics
    if d.kind == "fitted":
        model = FittedDynamics(FittedDynamicsConfig(
            n_clusters=d.n_clusters, max_buffer_samples=d.max_buffer_samples,
            em_iters=d.em_iters, strength=d.prior_strength, reg=d.cov_floor, seed=cfg.seed))
        if d.fit_state == "joint":  # the task rows from the kinematics (dgps.dynamics_lift)
            from dgps.dynamics_lift import JointSpaceFittedDynamics
            model = JointSpaceFittedDynamics(model, lambda q, qd, c: task.state_jacobian(q, qd, c), n,
                                             train_ids, task_floor=d.cov_floor)
    else:
        model = AnalyticDynamics(sim, lambda q, qd, c: task.state_jacobian(q, qd, c), n, train_ids,
                                 cov_floor=d.cov_floor, task_rows=d.analytic_task_rows)
    if _pipelined(cfg, device) and cfg.iterations > 1 and cfg.supervised_worker:
        supervised_worker(cfg.threads)  # the child imports torch while iteration 0 runs
    torch.manual_seed(cfg.seed)
    policy = GlobalPolicy(task.dX, task.dU, hidden=tuple(cfg.task.policy.hidden)).to(device)
    return Components(cfg, robot, task, sim, model, policy, device, train_ids, test_ids)


# ----------------------------------------------------------------------------------------------
# sampling
# ----------------------------------------------------------------------------------------------
def _initial_joint_state(comp: Components, ids: torch.Tensor, n_per: int) -> tuple[torch.Tensor, torch.Tensor]:
    q0 = torch.stack([comp.task.conditions[i].q0 for i in ids.tolist()]).to(comp.device, torch.float64)
    q0 = q0.repeat_interleave(n_per, 0)
    return q0, torch.zeros_like(q0)


def _feature_frames(comp: Components, ids: torch.Tensor, n_per: int) -> dict:
    """The conditions' target and obstacle terms for the rollout kernels' features, once per rollout."""
    tgt, obs = comp.task.condition_frames(ids.repeat_interleave(n_per), torch.float64, comp.device)
    return comp.task.feature_frames(tgt, obs)


def sample_local(comp: Components, local: LinearGaussianPolicy, iteration: int) -> tuple[SampleBatch, Rollouts]:
    """N noisy rollouts of every local controller: samples [M, N, T, ...] and the joint states."""
    cfg = comp.cfg
    M, N, T, dU = local.M, cfg.samples, cfg.horizon, local.dU
    noise = exploration_noise(cfg.seed, iteration, comp.train_ids.tolist(), N, T, dU,
                              cfg.task.noise_smooth_sigma).to(comp.device)
    rep = lambda t: t.to(comp.device).repeat_interleave(N, 0)  # noqa: E731  [M, ...] -> [M*N, ...]
    offset = linear_gaussian_offset(rep(local.k), rep(local.chol), noise.reshape(M * N, T, dU))
    q0, qd0 = _initial_joint_state(comp, comp.train_ids, N)
    # the whole horizon in one Warp launch: controller and features inside (dgps.rollout_kernels)
    ro = simulate_linear_gaussian(comp.sim, _feature_frames(comp, comp.train_ids, N), q0, qd0, rep(local.K), offset)
    return _sample_batch(comp, ro, M, N, T, dU), ro


@torch.no_grad()
def noisy_policy_rollouts(comp: Components, ids: torch.Tensor, n: int, seed: int, stream: int) -> Rollouts:
    """n noisy rollouts of the global policy from each condition ids [C] (rows condition-major,
    [C * n]): u_t = mu_theta(x_t) + chol(Sigma_theta) noise_t, noise the smoothed exploration noise
    of (seed, stream, condition, sample) (`dgps.noise.exploration_noise`): a condition's noise does
    not depend on the other conditions."""
    cfg, T, dU = comp.cfg, comp.cfg.horizon, comp.task.dU
    noise = exploration_noise(seed, stream, ids.tolist(), n, T, dU, cfg.task.noise_smooth_sigma)
    noise = noise.to(comp.device, torch.float64).reshape(len(ids) * n, T, dU)
    noise = noise @ torch.linalg.cholesky(comp.policy.action_cov.to(noise)).mT  # [C*n, T, dU], N m
    net = comp.policy.rollout_fn()
    q0, qd0 = _initial_joint_state(comp, ids, n)
    return simulate_features(comp.sim, _feature_frames(comp, ids, n), q0, qd0, T,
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
    """Noise-free rollouts of pi_theta from every condition (train then test); final EE distance [C]."""
    from dgps.rollout_kernels import MAX_LAYERS

    ids = torch.arange(len(comp.task.conditions))
    q0, qd0 = _initial_joint_state(comp, ids, 1)
    frames, pol, T = _feature_frames(comp, ids, 1), comp.policy, comp.cfg.horizon
    layers = pol.relu_mlp_layers() if hasattr(pol, "relu_mlp_layers") else None
    if layers is not None and len(layers) <= MAX_LAYERS:  # the network inside the kernel: one launch
        ro = simulate_mlp(comp.sim, frames, q0, qd0, T, layers, pol.x_mean, pol.x_std)
    else:
        net = pol.rollout_fn()  # the forward pass without nn.Module's per-call layers
        ro = simulate_features(comp.sim, frames, q0, qd0, T, lambda t, x: net(x).to(torch.float64))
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
    of the Warp forward-pass kernel (`policy_expected_cost`). "torch": the triples' conditions
    are cut into pieces and packed into blocks of at most `block` conditions, one torch forward
    pass per block (its Python loop over t paid once per block; the state marginals alone are
    ~3 MB per condition, the joint [x; u] covariance is never formed).
    """
    from dgps.lqg import LinearGaussianDynamics, QuadraticCost
    from dgps.lqg.forward import expected_cost_batched, policy_expected_cost, state_marginals
    from dgps.lqg.fused import available

    dev = triples[0][0].K.device
    if backend == "warp" or (backend == "auto" and available(dev, triples[0][0].K.dtype)):
        return [policy_expected_cost(pol.K, pol.k, pol.cov, dyn, cost, backend="warp").cpu()
                for pol, dyn, cost in triples]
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
        mu_x, S_x = state_marginals(K, k, C, dyn)
        out.append(expected_cost_batched(K, k, C, mu_x, S_x, cost).cpu())
    return list(torch.cat(out).split([pol.M for pol, _, _ in triples]))


def initial_state(comp: Components) -> AlgoState:
    from dgps.init_controller import init_pd_policy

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
    from dgps.policy import closed_form_covariance, supervised_step, supervised_targets

    pc = comp.cfg.task.policy
    limit = comp.robot.torque_limit if comp.cfg.algo.clip_targets else None
    x, mu, prec = supervised_targets(samples, local, drop_worst_k=comp.cfg.algo.drop_worst, action_limit=limit)
    losses = supervised_step(comp.policy, x, mu, prec, iterations=pc.iterations, batch_size=pc.batch_size,
                             lr=pc.lr, generator=generator, optimizer=optimizer, worker=worker)
    comp.policy.action_cov.copy_(closed_form_covariance(prec, diagonal=True).to(comp.policy.action_cov))
    return float(losses[-50:].mean()) if len(losses) else float("nan")


def iteration(comp: Components, st: AlgoState, optimizer, generator, timer: PhaseTimer) -> tuple[AlgoState, dict]:
    """One pass of Algorithm 1's loop body; returns the new state and this iteration's metrics."""
    from dgps.good_bad import fit_good_bad, recentred_local, select_good_bad
    from dgps.linearize_policy import linearize_policy

    cfg, a, task = comp.cfg, comp.cfg.algo, comp.task
    k, T, M = st.iteration, cfg.horizon, task.n_train

    if st.ahead is not None:  # steps 3-4 ran beside the previous iteration's steps 9-10
        samples, ro, dyn, cost = (st.ahead[n] for n in ("samples", "rollouts", "dynamics", "cost"))
        timer.seconds.update(st.ahead["seconds"])
        timer.background.update(st.ahead["seconds"])
    else:
        samples, ro, dyn, cost = collect(comp, st.local, k, timer)
    if k == 0 and a.train_policy:  # catch pi_theta up to the initial controllers before linearizing it
        with timer("supervised"):
            supervised_update(comp, samples, st.local, optimizer, generator)
    with timer("pbar_fit"):  # step 5 (trajectory optimization: the trust region around p_i itself)
        pbar = (linearize_policy(comp.policy, samples, method=a.pbar_method) if a.kl_reference == "pbar"
                else st.local)
    with timer("good_bad"):  # step 6
        good = bad = good_idx = bad_idx = None
        if a.use_good or a.use_bad:
            good_idx, bad_idx = select_good_bad(samples.cost, a.n_good, a.n_bad, samples.usable())
            fit = lambda idx: fit_good_bad(samples, idx, a.good_bad_model, a.good_bad_cov, st.local)  # noqa: E731
            good = fit(good_idx) if a.use_good else None
            bad = fit(bad_idx) if a.use_bad else None
    with timer("step_size"):  # step 7
        # every Laplace expected cost this step needs, batched (laplace_costs)
        adapt = a.dualist_bounds == "authors_scaled" and (good is not None or bad is not None)
        triples = {}
        if st.prev is not None:
            p = st.prev
            triples.update(prev_pbar=(p["pbar"], p["dyn"], p["cost"]),
                           prev_local=(p["local"], p["dyn"], p["cost"]), pbar=(pbar, dyn, cost))
        if adapt:
            triples["cur"] = (st.local, dyn, cost)
            if bad is not None:
                triples["bad"] = (bad, dyn, cost)
        lc = dict(zip(triples, laplace_costs(*triples.values()))) if triples else {}
        step_mult = st.step_mult
        if st.prev is not None:
            step_mult, _, _ = update_step_mult(st.step_mult, lc["prev_pbar"], lc["prev_local"], lc["pbar"],
                                               a.min_step_mult, a.max_step_mult)
        eps = a.base_kl_step * step_mult * T
        bounds = st.bounds
        if bounds is not None and (good is not None or bad is not None):  # adaptive: last update's effect
            bounds = adapt_relative_bounds(bounds, _mean_sample_cost(samples), a.adapt_factor)
    with timer("dual_solve"):  # step 8
        reference = st.local
        if a.dualist_bounds in ("relative", "adaptive") and (good is not None or bad is not None):
            # the bounds are relative to where the plain MDGPS step would end (dgps/dualist_bounds.py)
            plain = dualist_update(dyn, cost, pbar, eps=eps, eta_init=st.eta, infeasible=a.dual_fallback)
            reference = _keep_failed(plain.policy, st.local, plain.ok if plain.ok is not None else ok_all(M))
            if a.good_bad_model == "local":  # g and b re-centred on that step instead of on p_i
                good = None if good is None else recentred_local(samples, good_idx, reference)
                bad = None if bad is None else recentred_local(samples, bad_idx, reference)
        chi, xi = dualist_bounds(
            a.dualist_bounds, T=T, chi=a.chi, xi=a.xi, reference=reference, dynamics=dyn, good=good, bad=bad,
            chi_rel=a.chi_rel if bounds is None else bounds.chi_rel,
            xi_rel=a.xi_rel if bounds is None else bounds.xi_rel, step_mult=step_mult,
            cost_bad=lc.get("bad", lc.get("cur")), cost_current=lc.get("cur"))
        res = dualist_update(dyn, cost, pbar, good, bad, eps=eps, chi=chi, xi=xi, max_omega=a.max_omega,
                             max_nu=a.max_nu, eta_init=st.eta, infeasible=a.dual_fallback,
                             **({"omega_init": st.omega, "nu_init": st.nu} if a.warm_multipliers else {}))
        ok = res.ok if res.ok is not None else ok_all(M)
        new_local = _keep_failed(res.policy, st.local, ok)
        if bounds is not None:  # what the adaptive rule judges at the next iteration
            bounds = BoundState(bounds.chi_rel, bounds.xi_rel, bounds.last_cost,
                                (res.omega.cpu() > 0) & ok.cpu(), (res.nu.cpu() > 0) & ok.cpu())
    # the next iteration's steps 3-4 need only new_local (seeded noise, the dynamics model's own
    # state): a thread runs them beside steps 9-10 (torch and Warp release the GIL in their
    # kernels). CPU only: Warp's scoped CUDA stream is per device, not per thread.
    ahead = None
    pending = None
    worker = None
    if _pipelined(cfg, comp.device) and k + 1 < cfg.iterations:
        model_state = comp.dynamics_model.state_dict()  # references: update() rebinds, never mutates
        bg_timer = timer.for_iteration(k + 1)
        pending = _pipeline_thread().submit(collect, comp, new_local, k + 1, bg_timer)
        # the Adam loop's small ops would share this process's GIL with the thread's
        worker = supervised_worker(cfg.threads) if cfg.supervised_worker and a.train_policy else None
    sl_loss, gro, dist = float("nan"), None, None
    try:
        if a.train_policy:
            with timer("supervised"):  # step 9
                sl_loss = supervised_update(comp, samples, new_local, optimizer, generator, worker)
            with timer("evaluation"):
                gro, dist = sample_global(comp)
    finally:
        if pending is not None:
            with timer("background_wait"):
                concurrent.futures.wait([pending])  # never return while it still changes the model
    if pending is not None:
        try:
            s1, ro1, dyn1, cost1 = pending.result()
            ahead = {"samples": s1, "rollouts": ro1, "dynamics": dyn1, "cost": cost1,
                     "seconds": dict(bg_timer.seconds), "model_state": model_state}
        except Exception as e:  # noqa: BLE001 - iteration k+1 redoes the work and raises it there,
            # after this iteration's checkpoint, exactly as with pipeline=false
            comp.dynamics_model.load_state_dict(model_state)
            log.info("pipeline: iteration %d's sampling/dynamics fit failed ahead (%s); redone in its turn", k + 1, e)

    d = task.cost.distance(samples.x)  # [M, N, T]
    safe = task.cost.safe_distance_cost(samples.x)  # [M, N]
    usable = samples.usable()
    sample_dist = final_distance(comp, ro, comp.train_ids.repeat_interleave(cfg.samples)).view(M, -1)
    sample_dist = torch.where(usable, sample_dist, torch.full_like(sample_dist, float("nan")))
    m = {
        "iteration": k,
        "safe_cost_total": float(safe[usable].sum()),
        "n_touch": int(((d < 0).any(-1) & usable).sum()),
        "n_unsafe": int(((d < cfg.task.cost.d_safe).any(-1) & usable).sum()),
        "n_failed_samples": int((~usable).sum()),
        "mean_sample_cost": float(samples.total_cost()[usable].mean()),
        "sample_dist_train": float(sample_dist.nanmean()),
        "n_passes": int(res.n_passes),
    }
    act = constraint_activity(res.kl_good, chi, res.omega, res.kl_bad, xi, res.nu, a.max_omega, a.max_nu)
    if good is not None or bad is not None:
        for name in ("good", "bad"):
            if (good if name == "good" else bad) is not None:
                for what in ("active", "met", "capped"):
                    m[f"{name}_{what}_frac"] = float(act[f"{name}_{what}"].double().mean())
    if dist is not None:
        m["final_dist_train"] = float(dist[: M].nanmean())
        m["supervised_loss"] = sl_loss
        if len(comp.test_ids):
            m["final_dist_test"] = float(dist[M:].nanmean())
    for i in range(M):
        m[f"sample_dist_c{i}"] = float(sample_dist[i].nanmean())
        if dist is not None:
            m[f"final_dist_c{i}"] = float(dist[i])
        m[f"eps_c{i}"] = float(eps[i])
        m[f"step_mult_c{i}"] = float(step_mult[i])
        m[f"kl_prior_c{i}"] = float(res.kl_prior[i])
        m[f"kl_good_c{i}"] = float(res.kl_good[i])
        m[f"kl_bad_c{i}"] = float(res.kl_bad[i])
        if chi is not None:  # the bounds of the constraints this variant has
            m[f"chi_c{i}"] = float(chi[i])
        if xi is not None:
            m[f"xi_c{i}"] = float(xi[i])
        m[f"eta_c{i}"] = float(res.eta[i])
        m[f"omega_c{i}"] = float(res.omega[i])
        m[f"nu_c{i}"] = float(res.nu[i])
        m[f"feasible_c{i}"] = int(bool(res.feasible[i]))
        m[f"fallback_c{i}"] = res.fallback[i] if res.fallback else "none"
        m[f"status_c{i}"] = res.status[i] if res.status else "none"
        m[f"update_ok_c{i}"] = int(bool(ok[i]))
    def warm(solved, last):  # a failed update keeps the last multiplier (where there is one)
        return torch.where(ok.cpu(), solved.cpu(), solved.cpu() if last is None else last.cpu())

    new = AlgoState(k + 1, new_local, step_mult, warm(res.eta, st.eta),
                    prev={"pbar": pbar, "local": new_local, "dyn": dyn, "cost": cost}, ahead=ahead,
                    omega=warm(res.omega, st.omega), nu=warm(res.nu, st.nu), bounds=bounds)
    extras = {"samples": samples, "rollouts": ro, "global_rollouts": gro, "good_idx": good_idx, "bad_idx": bad_idx}
    return new, {"metrics": m, **extras}


def ok_all(M: int) -> torch.Tensor:
    return torch.ones(M, dtype=torch.bool)


def _mean_sample_cost(samples: SampleBatch) -> torch.Tensor:
    """[M] mean total cost of each condition's usable samples (NaN where none is usable)."""
    total = samples.total_cost().to(torch.float64).cpu()
    usable = samples.usable().cpu()
    return torch.where(usable, total, torch.full_like(total, float("nan"))).nanmean(1)


def collect(comp: Components, local: LinearGaussianPolicy, k: int, timer: PhaseTimer):
    """Steps 3-4 of iteration k: (samples, rollouts, fitted dynamics, mean cost expansion)."""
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
    from dgps.supervised_worker import SupervisedWorker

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


# ----------------------------------------------------------------------------------------------
# the run: loop, outputs, checkpoints
# ----------------------------------------------------------------------------------------------
def _lg_dict(obj) -> dict | None:
    """LinearGaussianPolicy/-Dynamics/QuadraticCost -> {'type', every field incl. cached factors} (CPU).

    The cached factors (chol, inv_cov, ...) are saved as they are, not recomputed on load: the solver
    may have built them another way, and recomputing would break the bitwise resume."""
    if obj is None:
        return None
    return {"type": type(obj).__name__, **{n: t.detach().cpu() for n, t in obj._all_tensors().items()}}


def _lg_obj(d: dict | None, device):
    """Inverse of `_lg_dict`, on `device`."""
    if d is None:
        return None
    import dgps.lqg as lqg

    cls = getattr(lqg, d["type"])
    obj = object.__new__(cls)
    for n in cls._tensor_fields + cls._cached_fields:
        object.__setattr__(obj, n, d[n].to(device))
    return obj


def _arm_points(comp: Components, q: torch.Tensor) -> np.ndarray:
    """q [..., n] -> polyline points [..., n + 2, 3] (base, joints, end effector)."""
    with torch.no_grad():
        return comp.robot.link_poses(q.to(torch.float64).cpu())[..., :3, 3].numpy()


CHECKPOINT_FORMAT = 2


def _config_dict(cfg: Config) -> dict:
    from dataclasses import asdict

    return asdict(cfg)


def checkpoint_state(comp: Components, st: AlgoState, optimizer, generator, rows: list) -> dict:
    """Everything the next iteration needs (CPU tensors), plus the config and the metrics so far.

    Network weights and buffers (input standardization, Sigma_theta), Adam state, the supervised
    step's minibatch generator, torch/NumPy/Python (and CUDA) global RNGs, p_i, step multipliers,
    the eta, omega and nu warm starts, last iteration's pbar/p_i/dynamics/cost for the step rule, the dynamics
    model's state (sample buffer and GMM warm start).
    """
    import random

    prev = None if st.prev is None else {k: _lg_dict(v) for k, v in st.prev.items()}
    ck = {
        "format": CHECKPOINT_FORMAT, "config": _config_dict(comp.cfg),
        "iteration": st.iteration, "local": _lg_dict(st.local), "step_mult": st.step_mult.cpu(),
        "eta": st.eta.cpu(), "omega": st.omega, "nu": st.nu, "prev": prev,
        "bounds": None if st.bounds is None else st.bounds.as_dict(),
        "policy": _to(comp.policy.state_dict(), "cpu"),
        "optimizer": _to(optimizer.state_dict(), "cpu"),
        "generator": generator.get_state(), "torch_rng": torch.get_rng_state(),
        "numpy_rng": np.random.get_state(), "python_rng": random.getstate(),
        "dynamics_model": _to(st.ahead["model_state"] if st.ahead is not None
                              else comp.dynamics_model.state_dict(), "cpu"), "metrics": rows,
    }
    if comp.device.type == "cuda":
        ck["cuda_rng"] = torch.cuda.get_rng_state_all()
    return ck


def restore_state(comp: Components, ck: dict, optimizer, generator) -> AlgoState:
    """Inverse of `checkpoint_state`: loads learners and RNGs in place, returns the AlgoState."""
    import random

    comp.policy.load_state_dict(ck["policy"])
    optimizer.load_state_dict(ck["optimizer"])  # moves the state to the parameters' device
    generator.set_state(ck["generator"])
    torch.set_rng_state(ck["torch_rng"])
    if "numpy_rng" in ck:
        np.random.set_state(ck["numpy_rng"])
        random.setstate(ck["python_rng"])
    if "cuda_rng" in ck and comp.device.type == "cuda":
        torch.cuda.set_rng_state_all(ck["cuda_rng"])
    comp.dynamics_model.load_state_dict(_to(ck["dynamics_model"], comp.device))
    prev = None if ck["prev"] is None else {k: _lg_obj(v, comp.device) for k, v in ck["prev"].items()}
    return AlgoState(ck["iteration"], _lg_obj(ck["local"], comp.device), ck["step_mult"].cpu(),
                     ck["eta"].cpu(), prev, omega=ck.get("omega"), nu=ck.get("nu"),
                     bounds=None if ck.get("bounds") is None else BoundState.from_dict(ck["bounds"]))


def _to(obj, device):
    """Nested dicts/lists/tuples of tensors moved to `device` (other leaves unchanged)."""
    if torch.is_tensor(obj):
        return obj.to(device)
    if isinstance(obj, dict):
        return {k: _to(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to(v, device) for v in obj)
    return obj


def _check_resumable(cfg: Config, ck: dict, path: Path) -> None:
    """A checkpoint continues only the run it came from: every field outside RUN_CONTROL_FIELDS must match."""
    from dgps.config import RUN_CONTROL_FIELDS, ConfigError, flatten

    if "config" not in ck:
        return
    old, new = flatten(ck["config"]), flatten(_config_dict(cfg))
    diff = [k for k in sorted(set(old) | set(new))
            if k.split(".")[0] not in RUN_CONTROL_FIELDS and old.get(k) != new.get(k)]
    if diff:
        k = diff[0]
        raise ConfigError(f"config error: {k} = {new.get(k)!r}: the checkpoint {path} was written with "
                          f"{k} = {old.get(k)!r}; resume with the run's own config ({len(diff)} field(s) differ)")


def _load_for_resume(path: Path) -> dict:
    from dgps.config import ConfigError
    from dgps.run_io import load_checkpoint

    try:
        ck = load_checkpoint(path)
    except Exception as e:  # noqa: BLE001 - any unpickling problem is a bad file
        raise ConfigError(f"config error: resume: {str(path)!r} is not a readable checkpoint "
                          f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(ck, dict) or "iteration" not in ck or "policy" not in ck:
        raise ConfigError(f"config error: resume: {str(path)!r} is not a dgps checkpoint")
    return ck


def _recording_path(run_dir: Path, resumed: bool) -> Path:
    """rollouts.rrd for a fresh run; a resumed run continues in rollouts.resume<k>.rrd (k = 1, 2, ...)
    so the earlier recording is never overwritten (open them together in the viewer)."""
    if not resumed and not (run_dir / "rollouts.rrd").exists():
        return run_dir / "rollouts.rrd"
    k = 1
    while (run_dir / f"rollouts.resume{k}.rrd").exists():
        k += 1
    return run_dir / f"rollouts.resume{k}.rrd"


@dataclass
class _HookedTimer(PhaseTimer):
    """PhaseTimer that also passes each phase start to the crash-test hook (dgps.guards.test_hook)."""

    iteration: int = 0

    def for_iteration(self, k: int) -> "PhaseTimer":
        return _HookedTimer(iteration=k)

    @contextmanager
    def __call__(self, name: str):
        from dgps.guards import test_hook

        test_hook(name, self.iteration)
        with PhaseTimer.__call__(self, name):
            yield


class RunRows(list):
    """The metrics rows of `run`; `stopped_by` is the signal number that stopped the run early (or None)."""

    stopped_by: int | None = None


def _report_exclusions(comp: Components, out: dict, m: dict) -> None:
    """Log why samples were excluded and why condition updates were kept; count policy-rollout failures."""
    k, N = m["iteration"], comp.cfg.samples
    ro, samples = out["rollouts"], out["samples"]
    usable = samples.usable().reshape(-1).cpu()
    steps = dict((b, t) for b, t, _ in ro.failures())
    for b in torch.nonzero(~usable).flatten().tolist():
        why = (f"simulation non-finite at step {steps[b]}" if b in steps else "non-finite cost")
        log.warning("iteration %d: condition %d sample %d excluded from every fit: %s", k, b // N, b % N, why)
    gro = out["global_rollouts"]
    if gro is None:  # no global policy (algo=trajopt)
        gro_failures = []
    else:
        m["n_failed_policy_rollouts"] = int((~gro.finite).sum())
        gro_failures = gro.failures()
    for b, t, _ in gro_failures:
        log.warning("iteration %d: global policy rollout from condition %d went non-finite at step %d", k, b, t)
    for i in range(comp.task.n_train):
        if not m.get(f"update_ok_c{i}", 1):
            log.warning("iteration %d: condition %d keeps its previous controller (update failed; fallback %s, "
                        "feasible %s)", k, i, m.get(f"fallback_c{i}"), m.get(f"feasible_c{i}"))


def run(cfg: Config, run_dir: Path) -> RunRows:
    """Train for cfg.iterations, resuming from run_dir/checkpoints/last.pt if present; returns the metrics rows.

    After every iteration (every `checkpoint_every`) last.pt is replaced atomically, so a run killed
    at any point resumes from its last complete iteration; on the CPU the resumed run's metrics
    (except seconds_*) and weights are bitwise those of an uninterrupted run. SIGINT/SIGTERM stop
    after the current iteration's checkpoint (`RunRows.stopped_by`). NaN/Inf never reach the
    network (a non-finite supervised step is rolled back: policy_update_ok = 0), the checkpoint
    (refused) or metrics.csv (empty cell, counted in n_nonfinite_metrics).
    """
    import copy

    from dgps.guards import NonFiniteError, clean_metrics, find_nonfinite, test_hook
    from dgps.recording import RolloutRecorder
    from dgps.run_io import MetricsTable, remove_stale_temporaries, save_checkpoint

    run_dir = Path(run_dir)
    ck_dir = run_dir / "checkpoints"
    ck_dir.mkdir(parents=True, exist_ok=True)
    for p in remove_stale_temporaries(ck_dir) + remove_stale_temporaries(run_dir):
        log.info("removed %s left by an interrupted write", p)
    comp = build(cfg)
    optimizer = make_optimizer(comp.policy, lr=cfg.task.policy.lr)
    generator = torch.Generator().manual_seed(cfg.seed)
    st = initial_state(comp)
    rows: list[dict] = []
    last = ck_dir / "last.pt"
    resumed = last.exists()
    if resumed:
        ck = _load_for_resume(last)
        _check_resumable(cfg, ck, last)
        st = restore_state(comp, ck, optimizer, generator)
        rows = list(ck["metrics"])
        log.info("resumed from %s at iteration %d", last, st.iteration)
        print(f"resumed from {last} at iteration {st.iteration}", flush=True)  # the console shows warnings only
    table = MetricsTable(run_dir / "metrics.csv", rows)
    if resumed and rows:
        table.write()  # drop rows of an iteration that finished after its checkpoint was taken
    names = [f"train_{i}" for i in range(comp.task.n_train)] + [f"test_{i}" for i in range(len(comp.test_ids))]
    rec = RolloutRecorder(_recording_path(run_dir, resumed) if cfg.record else None, run_name=run_dir.name,
                          spawn=cfg.spawn_viewer, time_stride=cfg.record_stride, robot=comp.robot)
    conds = comp.task.conditions
    rec.log_scene(torch.stack([c.target_position for c in conds]).numpy(),
                  torch.stack([c.obstacle_position for c in conds]).numpy(),
                  comp.task.obstacle_radius, comp.task.obstacle_height, names)
    stop = _StopFlag()
    bar = _progress(cfg, st.iteration)
    console = contextlib.ExitStack()  # with the bar, the loop's warnings become its warn= count
    warned = console.enter_context(folded_warnings(fold=cfg.progress))
    try:
        while st.iteration < cfg.iterations and not stop.requested:
            k = st.iteration
            timer = _HookedTimer(iteration=k)
            snapshot = copy.deepcopy((comp.policy.state_dict(), optimizer.state_dict()))
            st, out = iteration(comp, st, optimizer, generator, timer)
            m = out["metrics"]
            bad_net = find_nonfinite(comp.policy.state_dict())
            m["policy_update_ok"] = int(not bad_net)
            if bad_net:  # never let a NaN into the network: roll the supervised step back
                log.warning("iteration %d: the supervised step made %s non-finite; keeping the previous weights",
                            k, ", ".join(bad_net))
                comp.policy.load_state_dict(snapshot[0])
                optimizer.load_state_dict(snapshot[1])
            _report_exclusions(comp, out, m)
            with timer("logging"):
                M, N = comp.task.n_train, cfg.samples
                q = out["rollouts"].q.view(M, N, cfg.horizon + 1, -1)
                rec.log_rollouts(m["iteration"], names[:M], _arm_points(comp, q), cfg.task.dt,
                                 good=None if out["good_idx"] is None else out["good_idx"].cpu().numpy(),
                                 bad=None if out["bad_idx"] is None else out["bad_idx"].cpu().numpy(), q=q)
                if out["global_rollouts"] is not None:
                    gq = out["global_rollouts"].q
                    rec.log_rollouts(m["iteration"], names, _arm_points(comp, gq)[:, None], cfg.task.dt,
                                     label="policy", q=gq[:, None])
            for name, sec in timer.seconds.items():
                m[f"seconds_{name}"] = sec
            m["seconds_iteration"] = timer.total()
            m, nonfinite = clean_metrics(m)
            m["n_nonfinite_metrics"] = len(nonfinite)
            if nonfinite:
                log.warning("iteration %d: non-finite metrics written as empty cells: %s", k, ", ".join(nonfinite))
            rec.log_metrics(k, {n: v for n, v in m.items() if v is not None and not n.startswith("fallback")})
            table.append(m)
            rows = table.rows
            test_hook("metrics_write", k)
            if st.iteration % cfg.checkpoint_every == 0 or st.iteration == cfg.iterations or stop.requested:
                state = checkpoint_state(comp, st, optimizer, generator, rows)
                bad = find_nonfinite(state)
                if bad:
                    raise NonFiniteError(f"iteration {k}: the new state holds non-finite values at {', '.join(bad)}; "
                                         f"refusing to checkpoint it (the last checkpoint is intact)")
                save_checkpoint(last, state, before_replace=lambda: test_hook("checkpoint_write", k))
                test_hook("checkpointed", k)
                # atomic like last.pt: `dgps.eval` may read the newest one while the run goes on
                save_checkpoint(ck_dir / f"policy_iter{k:03d}.pt", comp.policy.state_dict())
            bar.update(1)
            bar.set_postfix(safe=f"{m['safe_cost_total']:.3g}", dist=_fmt(m.get("final_dist_train")),
                            samples=_fmt(m.get("sample_dist_train")),
                            cost=f"{m['mean_sample_cost']:.3g}", s=f"{m['seconds_iteration']:.1f}",
                            **({"warn": warned.count} if warned.count else {}))
    finally:
        bar.close()
        console.close()
        rec.close()
        stop.restore()
    if warned.count:
        log.warning("%d warning(s) during the run, counted as warn= on the bar: see %s", warned.count,
                    run_dir / "train.log")
    if cfg.figures and rows:
        from dgps.figures import plot_run

        plot_run(run_dir, title=f"{cfg.task.name} {cfg.algo.name} {cfg.dynamics.kind} seed {cfg.seed}")
    result = RunRows(rows)
    if stop.requested:
        result.stopped_by = stop.signum
        log.warning("stopped by signal %s after iteration %d; resume by running again in %s", stop.signum,
                    st.iteration, run_dir)
    return result


def _fmt(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def _progress(cfg: Config, start: int):
    from tqdm.auto import tqdm

    return tqdm(total=cfg.iterations, initial=start, desc=f"{cfg.algo.name} s{cfg.seed}", disable=not cfg.progress,
                dynamic_ncols=True)


class _StopFlag:
    """SIGINT/SIGTERM ask the loop to stop after the current iteration's checkpoint; a second one stops now."""

    def __init__(self):
        import signal

        self.requested = False
        self.signum: int | None = None
        self._old = {}
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread
                pass

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        self.signum = signum
        log.warning("signal %d: finishing this iteration and its checkpoint, then stopping", signum)

    def restore(self):
        import signal

        for sig, h in self._old.items():
            signal.signal(sig, h)
