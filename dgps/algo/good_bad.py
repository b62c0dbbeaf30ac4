"""Good and bad trajectory distributions g_i, b_i (Algorithm 1 step 6, docs/design.md section 3.10).

Per condition the usable samples are ranked by total cost (algo.rank_by=cost) or by their
safe-distance cost alone (rank_by=safety, `ranking_cost`); g is fitted to the n_good lowest and
b to the n_b highest by the same per-t regression as pbar (dgps.policy.linearize), with a fixed
covariance (default 0.03 I, the authors' value) or a floor on the fitted residual covariance.
Ranking is a stable sort, so ties go to the lower sample index for both g and b.
`fit_variant` is step 6 for a variant: which of g and b it fits, for its constraints and, with
the authors' multiplier order, for the augmented cost.
"""
from __future__ import annotations

from typing import Literal

import torch

from dgps.policy.linearize import fit_linear_gaussian
from dgps.lqg import LinearGaussianPolicy
from dgps.task.sampling import SampleBatch

__all__ = ["rank_samples", "select_good_bad", "drop_worst_mask", "fit_trajectory_distribution", "fit_good_bad",
           "recentred_local", "GOOD_BAD_MODELS", "RANK_BY", "sample_safe_cost", "ranking_cost", "fit_variant"]

RANK_BY = ("cost", "safety")


def _check_cost(cost: torch.Tensor, valid: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """cost [M, N, T] or [M, N] -> totals [M, N]; valid [M, N] (default all) & finite totals."""
    if cost.dim() not in (2, 3):
        raise ValueError(f"cost: expected shape [M, N, T] (or totals [M, N]), got {list(cost.shape)}")
    total = cost.sum(-1) if cost.dim() == 3 else cost
    M, N = total.shape
    if valid is None:
        valid = torch.ones(M, N, dtype=torch.bool, device=total.device)
    valid = torch.as_tensor(valid, device=total.device)
    if valid.dtype != torch.bool or tuple(valid.shape) != (M, N):
        raise ValueError(f"valid: expected a bool tensor of shape [M, N] = [{M}, {N}], got "
                         f"{valid.dtype} {list(valid.shape)}")
    return total, valid & torch.isfinite(total)


def rank_samples(cost: torch.Tensor, valid: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Ascending total-cost order per condition, usable samples first.

    cost [M, N, T] (or totals [M, N]), valid [M, N] -> (order [M, N] long, n_usable [M]).
    Stable: equal totals keep increasing sample index.
    """
    total, ok = _check_cost(cost, valid)
    key = torch.where(ok, total.to(torch.float64), torch.full_like(total, float("inf"), dtype=torch.float64))
    order = torch.sort(key, dim=1, stable=True).indices
    return order, ok.sum(1)


def select_good_bad(cost: torch.Tensor, n_good: int, n_bad: int, valid: torch.Tensor | None = None,
                    return_ok: bool = False):
    """Indices of the n_good lowest- and n_bad highest-total-cost usable samples per condition.

    cost [M, N, T] (or totals [M, N]); valid [M, N]. Returns good_idx [M, n_good] (best first) and
    bad_idx [M, n_bad] (worst first), disjoint when a condition has >= n_good + n_bad usable
    samples. Ties: the lower sample index ranks as the better one, so among equal costs g takes
    the lowest indices and b the highest. With return_ok, also ok [M] bool: False where a
    condition has fewer than n_good + n_bad usable samples (its indices then overlap or, below
    max(n_good, n_bad) usable samples, include unusable ones; do not fit to it).
    """
    total, _ = _check_cost(cost, valid)
    N = total.shape[1]
    if n_good < 0 or n_bad < 0 or n_good + n_bad > N:
        raise ValueError(f"n_good, n_bad: need n_good >= 0, n_bad >= 0 and n_good + n_bad <= N = {N}, "
                         f"got n_good = {n_good}, n_bad = {n_bad}")
    order, n_ok = rank_samples(cost, valid)
    good = order[:, :n_good]
    # the worst usable sample sits at position n_ok - 1; walk back from there
    pos = (n_ok[:, None] - 1 - torch.arange(n_bad, device=order.device)).clamp_min(0)
    bad = torch.gather(order, 1, pos)
    if return_ok:
        return good, bad, n_ok >= n_good + n_bad
    return good, bad


def drop_worst_mask(cost: torch.Tensor, k: int, valid: torch.Tensor | None = None) -> torch.Tensor:
    """[M, N] bool: True except for each condition's k highest-total-cost usable samples.

    Unusable samples stay True here (the caller combines with its own usability mask).
    """
    total, _ = _check_cost(cost, valid)
    M, N = total.shape
    if not 0 <= k < N:
        raise ValueError(f"drop_worst_k: must lie in [0, N) = [0, {N}), got {k}")
    if k == 0:
        return torch.ones(M, N, dtype=torch.bool, device=total.device)
    _, bad = select_good_bad(total, 0, k, valid)
    _, ok = _check_cost(cost, valid)
    keep = torch.ones(M, N, dtype=torch.bool, device=total.device)
    keep.scatter_(1, bad, False)
    return keep | ~ok


def fit_trajectory_distribution(samples: SampleBatch, idx: torch.Tensor, cov: float | torch.Tensor = 0.03,
                                cov_mode: Literal["fixed", "floor"] = "fixed",
                                prior_strength: float = 1e-4) -> LinearGaussianPolicy:
    """TVLG fitted to the selected samples of each condition (g or b).

    samples [M, N, T, ...], idx [M, n] (from select_good_bad). One sample: open loop, K = 0,
    k = its actions. Several: per-t regression of u on x (dgps.policy.linearize.fit_linear_gaussian,
    prior K0 = 0). cov: a float c (c I), [dU, dU] or per condition and step [M, T, dU, dU] (for
    example the local controller's own covariance, algo.good_bad_cov_mode=local); cov_mode "fixed"
    uses it as the covariance,
    "floor" raises the fitted residual covariance's eigenvalues to at least those of c I
    (a float c is required there). Returns float64 K [M, T, dU, dX], k [M, T, dU], cov [M, T, dU, dU].
    """
    if cov_mode not in ("fixed", "floor"):
        raise ValueError(f"cov_mode: expected 'fixed' or 'floor', got {cov_mode!r}")
    sub = samples.select(idx)
    M, n, T, dX = sub.x.shape
    dU = sub.dU
    dev = sub.device
    if n == 1:
        K = torch.zeros(M, T, dU, dX, dtype=torch.float64, device=dev)
        k = sub.u[:, 0].to(torch.float64)
        resid = torch.zeros(M, T, dU, dU, dtype=torch.float64, device=dev)
    else:
        K, k, resid = fit_linear_gaussian(sub.x, sub.u, sub.usable(), prior_strength)
    eye = torch.eye(dU, dtype=torch.float64, device=dev)
    if cov_mode == "fixed":
        c = torch.as_tensor(cov, dtype=torch.float64, device=dev)
        c = c * eye if c.dim() == 0 else c
        if tuple(c.shape) not in ((dU, dU), (M, T, dU, dU)):
            raise ValueError(f"cov: expected a float or shape [dU, dU] = [{dU}, {dU}] or [M, T, dU, dU] = "
                             f"[{M}, {T}, {dU}, {dU}], got {list(c.shape)}")
        C = c.expand(M, T, dU, dU).contiguous()
    else:
        if isinstance(cov, torch.Tensor) and cov.numel() != 1:
            raise ValueError("cov: cov_mode='floor' needs a float floor value")
        floor = float(cov)
        if floor <= 0:
            raise ValueError(f"cov: the floor must be > 0, got {floor}")
        ev, V = torch.linalg.eigh(resid)
        C = (V * ev.clamp_min(floor)[..., None, :]) @ V.mT
        C = 0.5 * (C + C.mT)
    return LinearGaussianPolicy(K, k, C)


def recentred_local(samples: SampleBatch, idx: torch.Tensor, local: LinearGaussianPolicy) -> LinearGaussianPolicy:
    """The local controller p_i re-centred on the selected samples: p_i's gains K and covariance,
    with k_t chosen so that the mean action at each selected sample's state is that sample's action
    (the mean of u - K x over the selected usable samples). KL(p_i || this) is then
    0.5 sum_t d_t' C_t^-1 d_t with d_t the selected samples' mean deviation from p_i's mean action:
    how far the best (worst) samples' exploration departed from p_i, in units of its own noise,
    with no term from the gains (an open-loop g would pull K towards 0).

    samples [M, N, T, ...], idx [M, n]; returns float64 K [M, T, dU, dX], k [M, T, dU], cov.
    """
    sub = samples.select(idx)
    K = local.K.to(torch.float64)
    x, u = sub.x.to(torch.float64), sub.u.to(torch.float64)
    resid = u - (K.unsqueeze(1) @ x.unsqueeze(-1)).squeeze(-1)  # [M, n, T, dU]
    w = sub.usable().to(torch.float64)[:, :, None, None]
    k = (resid * w).sum(1) / w.sum(1).clamp_min(1.0)
    return LinearGaussianPolicy(K.clone(), k, local.cov.to(torch.float64).clone())


GOOD_BAD_MODELS = ("open_loop", "samples", "local_cov", "local")


def fit_good_bad(samples: SampleBatch, idx: torch.Tensor, model: str, cov: float,
                 local: LinearGaussianPolicy) -> LinearGaussianPolicy:
    """g or b for `algo.good_bad_model`:
    - "open_loop": the authors' fit (one sample: its actions, K = 0) with covariance cov I;
    - "samples": the same fit with the selected samples' residual covariance, floored at cov I
      (with one sample, the floor);
    - "local_cov": the open-loop fit with the current local controller's covariance;
    - "local": `local` re-centred on the selected samples (`recentred_local`): its gains and
      covariance, so that neither the covariance nor the feedback gains add to KL(local || g).
      The loop passes p_i here, and with relative bounds re-centres the plain MDGPS step instead
      (dgps.algo.mdgps.iteration, step 8), so that the KL to g measures only the mean offset from
      that step.
    """
    if model == "open_loop":
        return fit_trajectory_distribution(samples, idx, cov)
    if model == "samples":
        return fit_trajectory_distribution(samples, idx, cov, cov_mode="floor")
    if model == "local_cov":
        return fit_trajectory_distribution(samples, idx, local.cov.to(torch.float64))
    if model == "local":
        return recentred_local(samples, idx, local)
    raise ValueError(f"algo.good_bad_model: expected one of {GOOD_BAD_MODELS}, got {model!r}")


def sample_safe_cost(cost_model, x: torch.Tensor) -> torch.Tensor:
    """Each sample's safe-distance cost, the safe term's part of its total cost value: x
    [M, N, T, dX] -> [M, N], the sum over t of `cost_model.safe_cost_per_step(x)` (the configured
    safe kind, weighted as `evaluate_trajectory` adds it)."""
    return cost_model.safe_cost_per_step(x).sum(-1)


def ranking_cost(samples: SampleBatch, cost_model, rank_by: str) -> torch.Tensor:
    """What step 6 ranks the samples by (`select_good_bad`'s cost): "cost" the per-step costs
    samples.cost [M, N, T] themselves; "safety" each sample's safe-distance cost [M, N]
    (`sample_safe_cost`), except in a condition where it is 0 for every usable sample, which is
    ranked by the total cost [M, N] (the authors' bad_costs, robolearn/algos/dualism.py
    _update_good_samples / _update_bad_samples at 29f206b: "if this specific cost is zero, then use
    the total cost"; docs/authors_scenario.md 2.4)."""
    if rank_by == "cost":
        return samples.cost
    if rank_by != "safety":
        raise ValueError(f"algo.rank_by: expected one of {RANK_BY}, got {rank_by!r}")
    total = samples.cost.sum(-1).to(torch.float64)
    safe = sample_safe_cost(cost_model, samples.x).to(total)
    usable = samples.usable() & torch.isfinite(total)
    none = (torch.where(usable, safe, torch.zeros_like(safe)) == 0).all(-1, keepdim=True)  # [M, 1]
    return torch.where(none, total, safe)


def fit_variant(samples: SampleBatch, cost_model, algo, local: LinearGaussianPolicy):
    """Step 6 for the variant `algo` (AlgoConfig): (good, bad, good_idx, bad_idx, cost_good,
    cost_bad). good / bad: g and b of the constraints the variant uses (None without); cost_good /
    cost_bad: with algo.multiplier_order=authors, the g (b) that the bad (good) constraint's
    multiplier weighs in the augmented cost where the variant has no good (bad) constraint of its
    own (B-MDGPS: nu weighs -log g; dgps.lqg.sweep.multiplier_roles), else None. The samples are
    ranked by `ranking_cost` (algo.rank_by) among the usable ones."""
    good_idx, bad_idx = select_good_bad(ranking_cost(samples, cost_model, algo.rank_by), algo.n_good, algo.n_bad,
                                        samples.usable())
    def fit(idx):
        return fit_good_bad(samples, idx, algo.good_bad_model, algo.good_bad_cov, local)
    swapped = algo.multiplier_order == "authors"
    good = fit(good_idx) if algo.use_good else None
    bad = fit(bad_idx) if algo.use_bad else None
    cost_good = fit(good_idx) if swapped and algo.use_bad and not algo.use_good else None
    cost_bad = fit(bad_idx) if swapped and algo.use_good and not algo.use_bad else None
    return good, bad, good_idx, bad_idx, cost_good, cost_bad
