"""S runs of Algorithm 1 in lockstep: `lockstep_iteration` is `dgps.algo.mdgps.iteration` for S runs
of one task at one iteration, with the batched steps done once for all S x M conditions.

    3: sampling                  once: every run's controllers, each with its own seed's noise
    4: dynamics fit              per run (a fitted model's prior belongs to its run); the
                                 simulator's linearization (analytic, numdiff) once for all
    5-7: pbar, g / b, eps        per run (the same functions as a run alone)
    8: dual solves               once per variant: the runs that share cfg.algo, their conditions joined
    9: supervised step           per run, or stacked: every run's network in one Adam loop
    10: evaluation               per run

Every step is a function of `dgps.algo.mdgps` called on a run's own objects, or on several runs'
objects joined along the condition axis (`dgps.algo.condition_axis`). What a run computes depends
only on its own conditions (the rollouts and the dual solve treat each condition apart), so run
r's numbers are those of the same run alone (tests/test_lockstep.py): bitwise with step 9 per run,
to float32 rounding with it stacked; its seed, noise, network, dynamics model and warm starts are
its own. Two columns differ by design: n_passes counts
the shared dual solve's sweeps, and seconds_* time the whole lockstep iteration (metrics column
batch_runs says how many runs shared it).
"""
from __future__ import annotations

import copy
from contextlib import contextmanager

import torch

from dgps.algo import mdgps
from dgps.algo.components import Components
from dgps.algo.condition_axis import cat_conditions, split_conditions
from dgps.algo.execution import Overlap, collect_beside, collected_ahead, pipelined
from dgps.algo.mdgps import AlgoState
from dgps.algo.metrics import iteration_metrics
from dgps.algo.supervised import eq13_targets, fit_policy_covariance
from dgps.config import Config, ConfigError
from dgps.dynamics.analytic import AnalyticDynamics
from dgps.policy.network import clip_precision, supervised_steps
from dgps.run.callbacks import PhaseTimer
from dgps.task.cost import mean_expansion_over_usable
from dgps.task.sampling import sample_linear_gaussian, task_noise

__all__ = ["collect_runs", "check_batchable", "lockstep_iteration", "supervised_stacked", "SUPERVISED"]

# what may differ between the runs of one batch: the seed, the variant (cfg.algo: its dual solve
# is its own) and the run-control fields; everything else shapes the shared rollouts
_MAY_DIFFER = ("seed", "algo", "iterations", "record", "spawn_viewer", "record_stride", "figures", "progress",
               "checkpoint_every", "resume", "pipeline", "supervised_worker")


def check_batchable(cfgs: list[Config]) -> None:
    """Refuse (ConfigError, naming the field) runs that cannot share one batch: another task,
    horizon, N, device, dynamics or accel than the first run's, on-policy sampling, or variants
    with and without a global policy together."""
    from dgps.config import flatten
    from dataclasses import asdict

    first = flatten(asdict(cfgs[0]))
    for i, c in enumerate(cfgs):
        if c.algo.train_policy != cfgs[0].algo.train_policy:  # steps 9-10 run for all runs or for none
            raise ConfigError(f"config error: algo.train_policy = {c.algo.train_policy} in run {i}, "
                              f"{cfgs[0].algo.train_policy} in run 0: batch trajectory optimization (algo=trajopt) "
                              "apart from the variants with a global policy")
        if c.algo.sample_from != "local":
            raise ConfigError(f"config error: algo.sample_from = {c.algo.sample_from!r}: a batch samples the local "
                              "controllers only (allowed: local); run on-policy runs alone")
        here = flatten(asdict(c))
        for key in sorted(set(first) | set(here)):
            if key.split(".")[0] in _MAY_DIFFER:
                continue
            if first.get(key) != here.get(key):
                raise ConfigError(f"config error: {key} = {here.get(key)!r} in run {i}, {first.get(key)!r} in run 0: "
                                  f"the runs of a batch share everything but {', '.join(_MAY_DIFFER[:2])} "
                                  "and the run-control fields")


def lockstep_iteration(comps: list[Components], states: list[AlgoState], optimizers: list, generators: list,
                       timer: PhaseTimer, supervised=None) -> list[tuple[AlgoState, dict]]:
    """One pass of Algorithm 1's loop body for S runs at the same iteration; returns, per run,
    what `mdgps.iteration` returns (the new state and {"metrics", "samples", "rollouts",
    "global_rollouts", "good_idx", "bad_idx"}). `supervised(comps, samples, locals_, optimizers,
    generators, worker) -> [loss]` is step 9 for all runs (default: `mdgps.supervised_update` per
    run). Where every run pipelines (cfg.pipeline, CPU), iteration k+1's steps 3-4 run beside
    steps 9-10 as for a run alone (the new states' `ahead`): the same numbers."""
    k = states[0].iteration
    if any(st.iteration != k for st in states):
        raise ValueError(f"lockstep_iteration: the runs are at iterations {[st.iteration for st in states]}")
    S = len(comps)
    step9 = supervised or _supervised_each
    a0 = comps[0].cfg.algo

    # ------------------------------------------------------------------ steps 3-4: collect
    if all(st.ahead is not None for st in states):  # done beside the last iteration's steps 9-10
        for st in states:
            collected_ahead(st.ahead, timer)  # the same phases for every run: the timer's once
        samples, ro, dyn, cost = ([st.ahead[n] for st in states] for n in ("samples", "rollouts", "dynamics", "cost"))
    else:
        samples, ro, dyn, cost = collect_runs(comps, [st.local for st in states], k, timer)
    if k == 0 and a0.train_policy:  # catch pi_theta up to the initial controllers
        with timer("supervised"):
            step9(comps, samples, [st.local for st in states], optimizers, generators)

    # ------------------------------------------------------------------ steps 5-7: per run
    with timer("pbar_fit"):
        pbar = [mdgps.fit_pbar(c, st, s) for c, st, s in zip(comps, states, samples)]
    with timer("good_bad"):
        gb = [mdgps.fit_good_bad(c, st, s) for c, st, s in zip(comps, states, samples)]
    with timer("step_size"):
        step = [mdgps.adjust_step(c, st, s, g, p, d, e)
                for c, st, s, g, p, d, e in zip(comps, states, samples, gb, pbar, dyn, cost)]

    # ------------------------------------------------------------------ step 8: one dual solve per variant
    sol = [None] * S
    with timer("dual_solve"):
        for group in _variants(comps):
            j = lambda xs: cat_conditions([xs[r] for r in group])  # noqa: E731
            st_joined = _joined_state([states[r] for r in group])
            args = (j(samples), j(gb), j(step), j(pbar), j(dyn), j(cost))
            reference, gb_used, plain_eta = mdgps.relative_reference(comps[group[0]], st_joined, *args)
            joined = mdgps.solve_local(comps[group[0]], st_joined, gb_used, *args[2:], reference, plain_eta)
            for r, part in zip(group, split_conditions(joined, [comps[r].task.n_train for r in group])):
                sol[r] = part

    # ------------------------------------------------------------------ steps 9-10
    losses = [float("nan")] * S
    gro, dist = [None] * S, [None] * S
    with _next_collect_beside(comps, [s.local for s in sol], k, timer) as overlap:  # iteration k+1's steps 3-4
        if a0.train_policy:
            with timer("supervised"):  # step 9
                losses = step9(comps, samples, [s.local for s in sol], optimizers, generators, worker=overlap.worker)
            with timer("evaluation"):  # step 10
                for r, c in enumerate(comps):
                    gro[r], dist[r] = mdgps.sample_global(c)
    ahead = overlap.ahead or [None] * S

    out = []
    for r, c in enumerate(comps):
        m = iteration_metrics(c, k, samples[r], ro[r], step[r], sol[r], losses[r], dist[r])
        m["batch_runs"] = S
        s = sol[r]
        new = AlgoState(k + 1, s.local, step[r].step_mult, s.eta, ahead=ahead[r], omega=s.omega, nu=s.nu,
                        prev={"pbar": pbar[r], "local": s.local, "dyn": dyn[r], "cost": cost[r]}, bounds=s.bounds)
        out.append((new, {"metrics": m, "samples": samples[r], "rollouts": ro[r], "global_rollouts": gro[r],
                          "good_idx": s.good_bad.good_idx, "bad_idx": s.good_bad.bad_idx}))
    return out


# ---------------------------------------------------------------------- helpers
def collect_runs(comps: list[Components], locals_, k: int, timer: PhaseTimer):
    """Steps 3-4 of iteration k for every run: per run, what `mdgps.collect` returns (samples,
    rollouts, dynamics, cost), as four lists; one rollout launch for all runs."""
    with timer("sampling"):  # step 3, one batch of rollouts for every run
        drawn = _sample_runs(comps, locals_, k)
    samples = [d[0] for d in drawn]
    with timer("dynamics_fit"):  # step 4
        dyn = _fit_dynamics(comps, samples)
    with timer("cost_expansion"):
        cost = [mean_expansion_over_usable(c.task.cost, s) for c, s in zip(comps, samples)]
    return samples, [d[1] for d in drawn], dyn, cost


def _fit_dynamics(comps: list[Components], samples: list):
    """Step 4 of every run: one call for all runs where the model has no state of its own (the
    simulator's linearization, `dynamics=analytic|numdiff`: one launch for every run's sample
    states), else each run's model on its own samples (a fitted model's prior and buffer are its
    run's)."""
    models = [c.dynamics_model for c in comps]
    if len(models) > 1 and isinstance(models[0], AnalyticDynamics) and all(type(m) is type(models[0])
                                                                            for m in models):
        joined = copy.copy(models[0])  # the same settings (a batch shares its dynamics config)
        joined.condition_ids = torch.cat([m.condition_ids for m in models])
        return split_conditions(joined.update(cat_conditions(samples)), [s.M for s in samples])
    return [m.update(s) for m, s in zip(models, samples)]


@contextmanager
def _next_collect_beside(comps: list[Components], new_locals, k: int, timer: PhaseTimer):
    """`dgps.algo.execution.OverlappedExecution` for a batch: iteration k+1's `collect_runs` in the
    pipeline thread while the block runs steps 9-10 (the Adam loop in the supervised worker), where
    every run pipelines (`pipelined`) and goes on; `Overlap.ahead` is then one ahead dict per run
    (each with its dynamics model's state from before, for its checkpoint), else None. A failure
    ahead puts every model back and is redone in its turn, as for a run alone."""
    if not all(pipelined(c.cfg, c.device) and k + 1 < c.cfg.iterations for c in comps):
        yield Overlap()
        return
    with collect_beside(lambda t: list(zip(*collect_runs(comps, new_locals, k + 1, t))), comps, k, timer) as overlap:
        yield overlap


def _sample_runs(comps: list[Components], locals_, k: int):
    """Step 3 of every run in one call of the rollout engine: run r's samples are those
    `mdgps.collect` draws for it alone (its seed's noise, its controllers, its conditions)."""
    c0 = comps[0]
    N, T, dU = c0.cfg.samples, c0.cfg.horizon, locals_[0].dU
    noise = torch.cat([task_noise(c.cfg.task, c.cfg.seed, k, c.train_ids.tolist(), N, T, dU) for c in comps])
    ids = torch.cat([c.train_ids for c in comps])
    samples, ro = sample_linear_gaussian(c0, cat_conditions(locals_), noise, ids)
    sizes = [c.task.n_train for c in comps]
    return list(zip(split_conditions(samples, sizes), split_conditions(ro, [m * N for m in sizes])))


def _variants(comps: list[Components]) -> list[list[int]]:
    """The runs grouped by cfg.algo (one dual solve each), in order of first appearance."""
    groups: list[tuple[object, list[int]]] = []
    for r, c in enumerate(comps):
        for algo, members in groups:
            if algo == c.cfg.algo:
                members.append(r)
                break
        else:
            groups.append((c.cfg.algo, [r]))
    return [members for _, members in groups]


def _joined_state(states: list[AlgoState]) -> AlgoState:
    """What step 8 reads of the runs' states, joined: p_i, the warm starts and the bounds."""
    st0 = states[0]
    return AlgoState(st0.iteration, cat_conditions([s.local for s in states]),
                     cat_conditions([s.step_mult for s in states]), cat_conditions([s.eta for s in states]),
                     omega=cat_conditions([s.omega for s in states]), nu=cat_conditions([s.nu for s in states]),
                     bounds=cat_conditions([s.bounds for s in states]))


def supervised_stacked(comps, samples, locals_, optimizers, generators, worker=None) -> list[float]:
    """Step 9 of every run in one Adam loop (`dgps.policy.network.supervised_steps`: the runs'
    networks stacked, each with its own data, minibatches and Adam state); the same numbers as
    `_supervised_each` to float32 rounding. Needs one task.policy for all runs (a batch has it);
    with accel.supervised=graphed (CUDA) the loop's chunks are replayed from one CUDA graph."""
    pc = comps[0].cfg.task.policy
    data = [eq13_targets(c, s, p) for c, s, p in zip(comps, samples, locals_)]
    policies = [c.policy for c in comps]
    for p in policies:
        p.train()
    losses = supervised_steps(policies, [d[0] for d in data], [d[1] for d in data],
                              [clip_precision(d[2], pc.precision_clip) for d in data], pc.iterations,
                              pc.batch_size, generators, optimizers, worker=worker,
                              graphed=comps[0].cfg.accel.supervised == "graphed")
    for p in policies:
        p.eval()
    return [fit_policy_covariance(c, d[2], ls) for c, d, ls in zip(comps, data, losses)]


SUPERVISED = {"each": None, "stacked": supervised_stacked}


def _supervised_each(comps, samples, locals_, optimizers, generators, worker=None) -> list[float]:
    """Step 9 of every run, one after the other (each its own network, Adam state and minibatches)."""
    return [mdgps.supervised_update(c, s, p, o, g, worker) for c, s, p, o, g in zip(comps, samples, locals_,
                                                                                    optimizers, generators)]
