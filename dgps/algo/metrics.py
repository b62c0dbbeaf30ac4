"""The metrics row of one iteration (a row of metrics.csv): `iteration_metrics`.

Sample statistics (safe-distance cost, contacts, failures, final distances), the dual solve's
per-condition numbers (eps, step multiplier, KLs, bounds, multipliers, feasibility, fallback,
status, update flag; section 7.2 of docs/design.md), the dualist constraints' activity and the
global policy's evaluation. The runner adds policy_update_ok, n_failed_policy_rollouts,
seconds_* and n_nonfinite_metrics. With algo.safety_metrics, `safety_metrics` adds the columns of
the paper's iteration-3 mechanism (the bad sample's safety; after every other column).
"""
from __future__ import annotations

import torch

from dgps.algo.dualist_bounds import constraint_activity
from dgps.algo.good_bad import ranking_cost, sample_safe_cost, select_good_bad
from dgps.task.sampling import final_distance


def iteration_metrics(comp, k: int, samples, ro, step, sol, sl_loss: float, dist: torch.Tensor | None) -> dict:
    """The row of iteration k: comp the run's `dgps.algo.components.Components`; samples the SampleBatch
    [M, N, T, ...] and ro its rollouts [M*N, ...]; step the `StepSize` of step 7 and sol the
    `LocalSolve` of step 8 (per-condition tensors [M]); sl_loss the supervised loss and dist the
    final end-effector distances [C] of step 10's evaluation (train then test conditions; None
    without a global policy)."""
    cfg, task = comp.cfg, comp.task
    M = task.n_train
    res, ok, chi, xi, gb = sol.res, sol.ok, sol.chi, sol.xi, sol.good_bad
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
    a = cfg.algo
    act = constraint_activity(res.kl_good, chi, res.omega, res.kl_bad, xi, res.nu, a.max_omega, a.max_nu,
                              tol=a.kl_tol)
    for name, dist_ in (("good", gb.good), ("bad", gb.bad)):
        if dist_ is not None:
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
        m[f"eps_c{i}"] = float(step.eps[i])
        m[f"step_mult_c{i}"] = float(step.step_mult[i])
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
    if a.safety_metrics:
        m.update(safety_metrics(task.cost, samples, gb.bad_idx, a.rank_by, a.n_bad))
    return m


def safety_metrics(cost_model, samples, bad_idx: torch.Tensor | None, rank_by: str, n_bad: int) -> dict:
    """The columns of the paper's iteration-3 mechanism (a bad sample that hit the obstacle pushes
    the next update away): cost_model the task's `ReachingCost`; samples [M, N, T, ...]; bad_idx
    [M, n_bad] step 6's b samples, or None (a variant without b: the samples b would be, by
    rank_by among the usable ones, so that every variant has the columns).

    - b_safe_share, b_safe_share_c<i>: the b sample's safe-distance cost (`sample_safe_cost`, the
      safe term's part of its cost value) over its total cost, per condition (the mean over its b
      samples) and its mean over conditions;
    - n_b_touch, b_touch_c<i>: conditions whose b sample enters the obstacle (signed distance < 0
      at some step), their count and a 0/1 per condition;
    - b_least_safe_frac: the fraction of conditions where no usable sample is less safe than b
      (has a larger safe-distance cost; ties count, so a condition without any safe cost counts);
    - per_axis_hinge_total: the authors' metric, sum over the usable samples and the steps of
      `cost_model.per_axis_hinge` (unweighted, m).
    """
    usable = samples.usable()
    if bad_idx is None:
        _, bad_idx = select_good_bad(ranking_cost(samples, cost_model, rank_by), 0, n_bad, usable)
    bad_idx = bad_idx.to(usable.device)
    safe = sample_safe_cost(cost_model, samples.x).to(torch.float64)  # [M, N]
    total = samples.cost.sum(-1).to(torch.float64)
    touch = (cost_model.distance(samples.x) < 0).any(-1) & usable  # [M, N]
    b_safe, b_total = safe.gather(1, bad_idx), total.gather(1, bad_idx)  # [M, n_bad]
    share = torch.where(b_total != 0, b_safe / b_total, torch.full_like(b_total, float("nan"))).mean(1)  # [M]
    b_touch = touch.gather(1, bad_idx).any(1)
    worst = torch.where(usable, safe, torch.full_like(safe, -float("inf"))).max(1).values
    least = b_safe.max(1).values >= worst
    hinge = cost_model.per_axis_hinge(samples.x).sum(-1)  # [M, N]
    m = {"b_safe_share": float(share.mean()), "n_b_touch": int(b_touch.sum()),
         "b_least_safe_frac": float(least.double().mean()), "per_axis_hinge_total": float(hinge[usable].sum())}
    for i in range(share.shape[0]):
        m[f"b_safe_share_c{i}"] = float(share[i])
        m[f"b_touch_c{i}"] = int(bool(b_touch[i]))
    return m
