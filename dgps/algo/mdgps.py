"""Dualist GPS, Algorithm 1 of the paper: one loop body `iteration` whose steps are named functions.

    1: initialize p_i                                   `initial_state`  (PD-style TVLG)
    2: for iteration k = 1..K:                          `dgps.run.runner.run` (checkpoints, metrics.csv, signals)
    3:   run p_i to collect samples D_i                 `collect`        (dgps.task.sampling: seeded noise)
    4:   fit linear-Gaussian dynamics to D_i            `collect`        (fitted: GMM+NIW; analytic: Warp autodiff)
    5:   fit the linearized global policy pbar_i        `fit_pbar`       (regression or autograd Jacobian)
    6:   update g_i and b_i from D_i                    `fit_good_bad`   (best / worst; `relative_reference`)
    7:   adjust eps                                     `adjust_step`    (MDGPS step-size rule)
    8:   optimize p_i under the dualist constraints     `solve_local`    (batched dual solver)
    9:   optimize pi_theta (eq. 13)                     `supervised_update` (supervised step)
   10:   evaluate pi_theta                              `sample_global`  (noise-free rollouts)

A run is built by `dgps.algo.components.build`; steps 9-10 run through `dgps.algo.execution` (alone,
or beside iteration k+1's steps 3-4: cfg.pipeline); the metrics row is `dgps.algo.metrics`. MDGPS,
B-MDGPS, D-MDGPS and "MDGPS no k/N worst" differ only in which constraints step 8 uses and which
samples step 9 sees; the exploration noise is identical across variants.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import torch

from dgps.algo import good_bad
from dgps.algo.components import Components
from dgps.algo.dualist_bounds import BoundState, adapt_relative_bounds, dualist_bounds
from dgps.algo.execution import SerialExecution, collected_ahead, execution_for
from dgps.algo.init_controller import initial_controller
from dgps.algo.metrics import iteration_metrics
from dgps.algo.step_size import update_step_mult
from dgps.lqg import LinearGaussianPolicy, dualist_update
from dgps.lqg.backends import laplace_costs
from dgps.lqg.dual_reference import authors_update
from dgps.policy.linearize import linearize_policy
from dgps.algo.supervised import eq13_targets, fit_policy_covariance
from dgps.policy.network import clip_precision, supervised_step
from dgps.run.callbacks import PhaseTimer
from dgps.task.cost import mean_expansion_over_usable
from dgps.task.rollout_result import Rollouts
from dgps.task.sampling import SampleBatch, final_distance, initial_joint_state, sample_local, sample_policy


@dataclass
class AlgoState:
    """What carries over between iterations (all checkpointed)."""

    iteration: int
    local: LinearGaussianPolicy  # p_i, [M, T, ...]
    step_mult: torch.Tensor  # [M]
    eta: torch.Tensor  # [M], warm start of the dual solver
    prev: dict | None = None  # last iteration's pbar, new p_i, dynamics and cost, for the step rule
    ahead: dict | None = None  # steps 3-4 done ahead by the pipeline (not checkpointed: redone from `model_state`)
    omega: torch.Tensor | None = None  # [M], last multipliers of good / bad: the dual's warm pair
    nu: torch.Tensor | None = None
    bounds: BoundState | None = None  # the adaptive dualist bounds' state (algo.dualist_bounds=adaptive)


def initial_state(comp: Components) -> AlgoState:
    """Step 1: p_i the PD-style controllers of `task.init` (holding each start against gravity, or the authors')."""
    cfg, task = comp.cfg, comp.task
    q0 = torch.stack([task.conditions[i].q0 for i in comp.train_ids.tolist()]).to(torch.float64)
    hold = comp.sim.bias(q0.to(comp.device), torch.zeros_like(q0).to(comp.device)).cpu()  # gravity at q0
    local = initial_controller(cfg.task.init, q0, cfg.horizon, task.dX, hold_torque=hold).to(comp.device)
    M = task.n_train
    bounds = None
    if cfg.algo.dualist_bounds == "adaptive":
        bounds = BoundState(torch.full((M,), cfg.algo.chi_rel, dtype=torch.float64),
                            torch.full((M,), cfg.algo.xi_rel, dtype=torch.float64))
    return AlgoState(0, local, torch.full((M,), cfg.algo.init_step_mult, dtype=torch.float64),
                     torch.ones(M, dtype=torch.float64), bounds=bounds)


def iteration(comp: Components, st: AlgoState, optimizer, generator, timer: PhaseTimer,
              execution: SerialExecution | None = None) -> tuple[AlgoState, dict]:
    """One pass of Algorithm 1's loop body, steps 3-10 (docs/design.md section 2); returns the new
    state and {"metrics": the row of metrics.csv, "samples", "rollouts", "global_rollouts" (None
    without a global policy), "good_idx", "bad_idx"}. `execution` runs steps 9-10, with or without
    iteration k+1's steps 3-4 beside them (default: `execution_for(cfg)`, from cfg.pipeline)."""
    a, k = comp.cfg.algo, st.iteration
    execution = execution if execution is not None else execution_for(comp.cfg, comp.device)
    samples, ro, dyn, cost = collected_ahead(st.ahead, timer) or collect(comp, st.local, k, timer)  # steps 3-4
    if k == 0 and a.train_policy:  # catch pi_theta up to the initial controllers before linearizing it
        with timer("supervised"):
            supervised_update(comp, samples, st.local, optimizer, generator)
    with timer("pbar_fit"):  # step 5
        pbar = fit_pbar(comp, st, samples)
    with timer("good_bad"):  # step 6
        gb = fit_good_bad(comp, st, samples)
    with timer("step_size"):  # step 7
        step = adjust_step(comp, st, samples, gb, pbar, dyn, cost)
    with timer("dual_solve"):  # step 8, after the plain MDGPS step that relative bounds start from
        reference, gb, plain_eta = relative_reference(comp, st, samples, gb, step, pbar, dyn, cost)  # step 6's g, b re-centred
        sol = solve_local(comp, st, gb, step, pbar, dyn, cost, reference, plain_eta)  # step 8
    sl_loss, gro, dist = float("nan"), None, None  # trajectory optimization (no train_policy): no global policy
    # iteration k+1's steps 3-4 run beside steps 9-10 where the pipeline is on (else in their turn)
    with execution.next_collect_beside(collect, comp, sol.local, k, timer) as overlap:
        if a.train_policy:
            with timer("supervised"):  # step 9
                sl_loss = supervised_update(comp, samples, sol.local, optimizer, generator, overlap.worker)
            with timer("evaluation"):  # step 10
                gro, dist = sample_global(comp)
    m = iteration_metrics(comp, k, samples, ro, step, sol, sl_loss, dist)
    new = AlgoState(k + 1, sol.local, step.step_mult, sol.eta, ahead=overlap.ahead, omega=sol.omega, nu=sol.nu,
                    prev={"pbar": pbar, "local": sol.local, "dyn": dyn, "cost": cost}, bounds=sol.bounds)
    return new, {"metrics": m, "samples": samples, "rollouts": ro, "global_rollouts": gro,
                 "good_idx": sol.good_bad.good_idx, "bad_idx": sol.good_bad.bad_idx}


# ---------------------------------------------------------------------- the steps of `iteration`
@dataclass
class GoodBad:
    """Step 6's result: g_i and b_i (LinearGaussianPolicy [M, T, ...], None where the variant does
    not use it) and the samples they were fitted to, good_idx [M, n_good] / bad_idx [M, n_bad]
    (None for a variant that uses neither)."""

    good: LinearGaussianPolicy | None = None
    bad: LinearGaussianPolicy | None = None
    good_idx: torch.Tensor | None = None
    bad_idx: torch.Tensor | None = None
    cost_good: LinearGaussianPolicy | None = None  # g / b of the augmented cost alone (authors' multiplier
    cost_bad: LinearGaussianPolicy | None = None  # order without that constraint: good_bad.fit_variant)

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


def fit_pbar(comp: Components, st: AlgoState, samples: SampleBatch) -> LinearGaussianPolicy:
    """Step 5: pbar_i, the global policy linearized at the samples [M, T, ...] (section 3.9); with
    algo.kl_reference=previous (trajectory optimization) the trust region's centre is p_i itself."""
    a = comp.cfg.algo
    return linearize_policy(comp.policy, samples, method=a.pbar_method) if a.kl_reference == "pbar" else st.local


def fit_good_bad(comp: Components, st: AlgoState, samples: SampleBatch) -> GoodBad:
    """Step 6: g_i and b_i fitted to each condition's n_good best / n_bad worst usable samples by
    algo.rank_by (section 3.10), only for the variants that use them (`good_bad.fit_variant`)."""
    a = comp.cfg.algo
    if not (a.use_good or a.use_bad):
        return GoodBad()
    return GoodBad(*good_bad.fit_variant(samples, comp.task.cost, a, st.local))


def adjust_step(comp: Components, st: AlgoState, samples: SampleBatch, gb: GoodBad, pbar: LinearGaussianPolicy,
                dyn, cost) -> StepSize:
    """Step 7 (section 3.8): the step multiplier from last iteration's predicted against actual
    improvement (from iteration 1 on), eps_i = base_kl_step * step_mult_i * T, and what the
    dualist bounds chi_i / xi_i need (step 8 sets them: they may be relative to the plain step):
    the adaptive bounds moved by the last update's effect, the expected costs of authors_scaled.
    Every Laplace expected cost this step needs is batched in one `laplace_costs`."""
    a, T = comp.cfg.algo, comp.cfg.horizon
    adapt = a.dualist_bounds == "authors_scaled" and gb.used and st.iteration > 0  # iteration 0: fixed (authors')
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
        bounds = adapt_relative_bounds(bounds, samples.mean_usable_cost(), a.adapt_factor, a.kl_tol)
    return StepSize(step_mult, a.base_kl_step * step_mult * T, bounds, lc.get("bad", lc.get("cur")), lc.get("cur"))


def relative_reference(comp: Components, st: AlgoState, samples: SampleBatch, gb: GoodBad, step: StepSize,
                       pbar: LinearGaussianPolicy, dyn, cost) -> tuple[LinearGaussianPolicy, GoodBad, torch.Tensor | None]:
    """Before step 8: the policy the dualist bounds chi / xi are measured from, step 6's g_i, b_i as
    step 8 uses them, and the plain step's eta [M] (step 8's eta-only step, done; else None).
    p_i itself and g, b unchanged, except with relative bounds
    (algo.dualist_bounds=relative | adaptive, a variant with g or b; dgps/algo/dualist_bounds.py):
    there it is where the plain MDGPS step (KL(p || pbar) <= eps alone) ends, a condition whose plain step failed keeping p_i,
    and with algo.good_bad_model=local g and b are re-centred on it instead of on p_i."""
    a, M = comp.cfg.algo, len(step.eps)  # the run's conditions, or a lockstep batch's (dgps.algo.lockstep)
    if not (a.dualist_bounds in ("relative", "adaptive") and gb.used):
        return st.local, gb, None
    plain = dualist_update(dyn, cost, pbar, eps=step.eps, eta_init=st.eta, infeasible=a.dual_fallback,
                           kl_tol=a.kl_tol, backend=comp.accel.sweep)
    ok = plain.ok if plain.ok is not None else torch.ones(M, dtype=torch.bool)
    reference = plain.policy.where(ok, st.local)  # a condition whose plain step failed keeps p_i
    if a.good_bad_model == "local":
        recentre = lambda p, idx: None if p is None else good_bad.recentred_local(samples, idx, reference)  # noqa: E731
        gb = GoodBad(recentre(gb.good, gb.good_idx), recentre(gb.bad, gb.bad_idx), gb.good_idx, gb.bad_idx,
                     recentre(gb.cost_good, gb.good_idx), recentre(gb.cost_bad, gb.bad_idx))
    return reference, gb, plain.eta


def solve_local(comp: Components, st: AlgoState, gb: GoodBad, step: StepSize, pbar: LinearGaussianPolicy, dyn, cost,
                reference: LinearGaussianPolicy, plain_eta=None) -> LocalSolve:
    """Step 8 (sections 3.4-3.7): the new p_i [M, T, ...] from the batched dual solve under KL(p || pbar)
    <= eps and the dualist constraints to g and b, with bounds chi / xi relative to `reference`
    where the scheme is relative (`relative_reference`, whose plain_eta spares the solver its eta-only
    step). A condition whose update failed keeps its previous controller and its last multipliers (section 7.2)."""
    a, T, M = comp.cfg.algo, comp.cfg.horizon, len(step.eps)
    bounds = step.bounds
    chi, xi = dualist_bounds(
        a.dualist_bounds, T=T, chi=a.chi, xi=a.xi, reference=reference, dynamics=dyn, good=gb.good, bad=gb.bad,
        chi_rel=a.chi_rel if bounds is None else bounds.chi_rel,
        xi_rel=a.xi_rel if bounds is None else bounds.xi_rel, step_mult=step.step_mult,
        cost_bad=step.cost_bad, cost_current=step.cost_current, bad_mult=(a.min_bad_mult, a.max_bad_mult))
    batched = partial(dualist_update, search=a.dual_search, plain_eta=plain_eta)  # or the authors' scheme
    res = (batched if a.dual_solver == "batched" else authors_update)(
        dyn, cost, pbar, gb.good, gb.bad, eps=step.eps, chi=chi, xi=xi, max_omega=a.max_omega, max_nu=a.max_nu,
        eta_init=st.eta, infeasible=a.dual_fallback, kl_tol=a.kl_tol, backend=comp.accel.sweep,
        multiplier_order=a.multiplier_order, cost_good=gb.cost_good, cost_bad=gb.cost_bad,
        **({"omega_init": st.omega, "nu_init": st.nu} if a.warm_multipliers else {}))
    ok = res.ok if res.ok is not None else torch.ones(M, dtype=torch.bool)
    if bounds is not None:  # what the adaptive rule judges at the next iteration
        bounds = BoundState(bounds.chi_rel, bounds.xi_rel, bounds.last_cost,
                            (res.omega.cpu() > 0) & ok.cpu(), (res.nu.cpu() > 0) & ok.cpu())

    def warm(solved, last):  # a failed update keeps the last multiplier (where there is one)
        return torch.where(ok.cpu(), solved.cpu(), solved.cpu() if last is None else last.cpu())

    return LocalSolve(res.policy.where(ok, st.local), res, ok, chi, xi, gb, bounds,
                      *(warm(v, last) for v, last in zip(res.warm_start, (st.eta, st.omega, st.nu))))


def supervised_update(comp: Components, samples: SampleBatch, local: LinearGaussianPolicy,
                      optimizer: torch.optim.Optimizer, generator: torch.Generator, worker=None) -> float:
    """Step 9 (eq. 13): fit pi_theta to the local controllers at every kept sample state
    (the Adam loop in `worker`'s process if given: same numbers)."""
    pc = comp.cfg.task.policy
    x, mu, prec = eq13_targets(comp, samples, local)
    losses = supervised_step(comp.policy, x, mu, clip_precision(prec, pc.precision_clip), iterations=pc.iterations,
                             batch_size=pc.batch_size, lr=pc.lr, generator=generator, optimizer=optimizer,
                             worker=worker, trainer=comp.accel.supervised)
    return fit_policy_covariance(comp, prec, losses)


@torch.no_grad()
def sample_global(comp: Components) -> tuple[Rollouts, torch.Tensor]:
    """Step 10: noise-free rollouts of pi_theta from every condition (train then test); final EE distance [C]."""
    ids = torch.arange(len(comp.task.conditions))
    q0, qd0 = initial_joint_state(comp, ids, 1)
    ro = comp.accel.rollouts.network(comp.sim, comp.task, ids, q0, qd0, comp.cfg.horizon, comp.policy)
    return ro, final_distance(comp, ro, ids)
