"""The metrics row of one iteration (a row of metrics.csv): `iteration_metrics`.

Sample statistics (safe-distance cost, contacts, failures, final distances), the dual solve's
per-condition numbers (eps, step multiplier, KLs, bounds, multipliers, feasibility, fallback,
status, update flag; section 7.2 of docs/design.md), the dualist constraints' activity and the
global policy's evaluation. The runner adds policy_update_ok, n_failed_policy_rollouts,
seconds_* and n_nonfinite_metrics.
"""
from __future__ import annotations

import torch

from dgps.algo.dualist_bounds import constraint_activity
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
    return m
