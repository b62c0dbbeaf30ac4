"""The dualist bounds of one iteration: chi_i (KL to the good distribution, at most) and xi_i (KL
to the bad one, at least), per condition (Algorithm 1 step 7; docs/design.md section 3).

Why there are schemes. With the authors' literal bounds (chi T = 0.4 T, xi T = 60 T) and their
fixed good/bad covariance 0.03 I, the bounds do not act on either task: KL(p || g) has a floor
set by the covariances alone, 0.5 T (tr(Sigma_p / 0.03) - dU - log det(Sigma_p / 0.03)), about
1e4 for planar3's initial Sigma_p = 0.5 I against chi T = 200, so the good constraint can never
be met and omega sits at its cap; and KL(p || b) is 4e4-1e5 against xi T = 3e4, so the bad
constraint is slack and nu = 0. `constraint_scales` splits the KLs into those parts.

Schemes (`algo.dualist_bounds`):
- "fixed": chi T and xi T (the authors' literal values; `preset=paper`).
- "authors_scaled": the authors' scaling of the fixed bounds by the step multiplier and the cost
  ratio of b to p (`adapted_dualist_bounds`), from the second iteration on (the first keeps the
  fixed bounds: their multipliers start at 1).
- "relative": bounds relative to where the plain MDGPS step (the same eps, no good or bad)
  would end, p_plain, so that they bind by construction: chi_i = chi_rel KL(p_plain || g_i)
  (chi_rel < 1: the dualist update must end that much closer to g than MDGPS would) and
  xi_i = xi_rel KL(p_plain || b_i) (xi_rel > 1: that much further from b); both KLs under this
  iteration's fitted dynamics, as the solver measures them. It costs one extra eta-search.
  (Bounds relative to the current p_i instead do not bind for b: a step of eps = T nats moves
  p from b, which is centred near p_i, by more than any small multiple of KL(p_i || b) anyway;
  measured on planar3, KL(p_new || b) / KL(p_i || b) = 1.1-100 with nu = 0.)
- "adaptive": "relative" with chi_rel and xi_rel adjusted per condition each iteration from the
  improvement the last update brought, as eps is by the step-size rule (the paper's proposal for
  future work): where the samples' mean cost went down after an update whose constraint was
  active, its gap (1 - chi_rel, xi_rel - 1) widens by `adapt_factor` (up to its cap); where it
  went up, the gap narrows by the same factor (down to its floor), so a pull that does not pay
  fades out.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from dgps.lqg import LinearGaussianDynamics, LinearGaussianPolicy
from dgps.lqg.dual import KL_TOL
from dgps.lqg.forward import state_marginals
from dgps.lqg.kl import kl_divergence, kl_pieces
from dgps.config import chi_rel_max, xi_rel_min  # there: the config's check of chi_rel / xi_rel uses them too

__all__ = ["SCHEMES", "BoundState", "dualist_bounds", "adapt_relative_bounds", "constraint_activity",
           "constraint_scales", "chi_rel_max", "xi_rel_min", "gap_floors"]

SCHEMES = ("fixed", "authors_scaled", "relative", "adaptive")

# The solver counts a bound as met within its relative tolerance tol (algo.kl_tol, default KL_TOL):
# KL(p || g) <= chi (1 + tol), KL(p || b) >= xi (1 - tol). A relative bound therefore acts only
# where the plain MDGPS step violates it by more than that: chi_rel (1 + tol) < 1 and
# xi_rel (1 - tol) > 1, that is
# chi_rel < chi_rel_max(tol) and xi_rel > xi_rel_min(tol) (0.909 and 1.111 at tol = 0.1). Closer to
# 1 the update is the plain MDGPS step, reported "met" (the 0.95 / 1.05 sweep in RESULTS.md).


def gap_floors(tol: float = KL_TOL) -> tuple[float, float]:
    """The adaptive scheme's smallest gaps (1 - chi_rel, xi_rel - 1) under tolerance tol: 0.01
    beyond where the constraint stops acting, so that it keeps acting and can widen again."""
    return 1.0 - chi_rel_max(tol) + 0.01, xi_rel_min(tol) - 1.0 + 0.01


CHI_REL_MAX = chi_rel_max(KL_TOL)
XI_REL_MIN = xi_rel_min(KL_TOL)
# gap limits of the adaptive scheme at the default tolerance: 1 - chi_rel in [GAP_MIN_GOOD,
# GAP_MAX_GOOD], xi_rel - 1 in [GAP_MIN_BAD, GAP_MAX_BAD]
GAP_MIN_GOOD, GAP_MIN_BAD = gap_floors()
GAP_MAX_GOOD = 0.9
GAP_MAX_BAD = 10.0


@dataclass
class BoundState:
    """Per-condition state of the adaptive scheme (checkpointed with the algorithm state).

    chi_rel, xi_rel [M]: the current relative bounds; last_cost [M]: the samples' mean total cost
    of the iteration that set them; good_active, bad_active [M] bool: whether omega / nu were > 0
    in that iteration's update.
    """

    chi_rel: torch.Tensor
    xi_rel: torch.Tensor
    last_cost: torch.Tensor | None = None
    good_active: torch.Tensor | None = None
    bad_active: torch.Tensor | None = None

    def as_dict(self) -> dict:
        return {k: (None if v is None else v.cpu()) for k, v in vars(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "BoundState":
        return cls(**d)


def adapt_relative_bounds(state: BoundState, cost_now: torch.Tensor, factor: float,
                          tol: float = KL_TOL) -> BoundState:
    """One step of the adaptive scheme: `state` set at the last iteration, `cost_now` [M] the mean
    total cost of this iteration's samples (drawn from the controller that update produced).

    A gap widens (x factor) where the cost went down and its constraint was active, narrows
    (/ factor) where the cost went up, and stays where the constraint was slack or the cost is
    not finite. Gaps stay within [gap_floors(tol), (GAP_MAX_GOOD, GAP_MAX_BAD)], tol the solver's
    relative KL tolerance.
    """
    if state.last_cost is None:
        return BoundState(state.chi_rel, state.xi_rel, cost_now)
    improved = cost_now < state.last_cost
    worse = cost_now > state.last_cost
    fin = torch.isfinite(cost_now) & torch.isfinite(state.last_cost)

    def step(gap, active, floor, cap):
        up = fin & improved & active
        down = fin & worse & active
        g = torch.where(up, gap * factor, torch.where(down, gap / factor, gap))
        return g.clamp(floor, cap)

    floor_good, floor_bad = gap_floors(tol)
    good_gap = step(1.0 - state.chi_rel, state.good_active, floor_good, GAP_MAX_GOOD)
    bad_gap = step(state.xi_rel - 1.0, state.bad_active, floor_bad, GAP_MAX_BAD)
    return BoundState(1.0 - good_gap, 1.0 + bad_gap, cost_now)


def adapted_dualist_bounds(
    chi: torch.Tensor,
    xi: torch.Tensor,
    step_mult: torch.Tensor,
    cost_bad: torch.Tensor,
    cost_current: torch.Tensor,
    xi_ratio_range: tuple[float, float] = (0.1, 10.0),
    bad_mult: tuple[float, float] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The authors' scaling of the dualist bounds (an option, off by default; robolearn/algos/
    dualism.py at 29f206b, docs/authors_scenario.md 2.4), chi, xi, step_mult, costs [M].

    chi_i <- chi * clip(5 step_mult_i, 0.1, 10): a larger trust region for pbar also allows more
    distance from the good distribution; xi_i <- xi * clip(clip(cost_bad / cost_current,
    *xi_ratio_range), *bad_mult): the worse the bad distribution is compared with the current
    controller, the further away we must stay. xi_ratio_range is their min/max_bad_rel_diff
    (0.1, 10), bad_mult their min/max_bad_mult (algo.min_bad_mult, algo.max_bad_mult: 0.1, 3;
    None: no second clip).
    """
    chi_i = chi * torch.clamp(5.0 * step_mult, 0.1, 10.0)
    ratio = cost_bad / torch.where(cost_current.abs() > 1e-12, cost_current, torch.full_like(cost_current, 1e-12))
    ratio = torch.where(torch.isfinite(ratio), ratio, torch.ones_like(ratio))
    mult = torch.clamp(ratio, *xi_ratio_range)
    if bad_mult is not None:
        mult = torch.clamp(mult, *bad_mult)
    return chi_i, xi * mult


def dualist_bounds(scheme: str, *, T: int, chi: float, xi: float, reference: LinearGaussianPolicy,
                   dynamics: LinearGaussianDynamics, good: LinearGaussianPolicy | None,
                   bad: LinearGaussianPolicy | None, chi_rel: torch.Tensor | float | None = None,
                   xi_rel: torch.Tensor | float | None = None, step_mult: torch.Tensor | None = None,
                   cost_bad: torch.Tensor | None = None, cost_current: torch.Tensor | None = None,
                   bad_mult: tuple[float, float] | None = None
                   ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """(chi_i [M], xi_i [M]) totals over the horizon for the solver; None where good / bad is None.

    chi, xi: per-step bounds of the fixed schemes. reference: the policy the relative schemes
    measure from (the plain MDGPS step's solution). chi_rel, xi_rel (float or [M]): their
    factors. step_mult, cost_bad, cost_current [M], bad_mult: the authors' scaling
    (`adapted_dualist_bounds`); without the costs (cost_current None: the first iteration, where
    the authors' multipliers are 1) authors_scaled gives the fixed bounds.
    """
    if scheme not in SCHEMES:
        raise ValueError(f"algo.dualist_bounds: expected one of {SCHEMES}, got {scheme!r}")
    M = reference.M
    full = lambda v: torch.full((M,), float(v), dtype=torch.float64)  # noqa: E731
    if scheme in ("fixed", "authors_scaled"):
        chi_t, xi_t = full(chi * T), full(xi * T)
        if scheme == "authors_scaled" and cost_current is not None:
            chi_t, xi_t = adapted_dualist_bounds(chi_t, xi_t, step_mult, cost_bad, cost_current,
                                                 bad_mult=bad_mult)
        return (chi_t if good is not None else None), (xi_t if bad is not None else None)
    rel = lambda v: torch.as_tensor(v, dtype=torch.float64).expand(M).clone()  # noqa: E731
    chi_t = xi_t = None
    if good is not None:
        chi_t = rel(chi_rel) * kl_divergence(reference, good, dynamics).to(torch.float64).cpu()
    if bad is not None:
        xi_t = rel(xi_rel) * kl_divergence(reference, bad, dynamics).to(torch.float64).cpu()
    for name, v in (("chi", chi_t), ("xi", xi_t)):
        if v is not None and not bool(torch.isfinite(v).all()):
            raise FloatingPointError(f"{name}: the relative bound is not finite for conditions "
                                     f"{torch.nonzero(~torch.isfinite(v)).flatten().tolist()} "
                                     f"(KL of the reference policy under the fitted dynamics)")
    return chi_t, xi_t


def constraint_activity(kl_good: torch.Tensor, chi: torch.Tensor | None, omega: torch.Tensor,
                        kl_bad: torch.Tensor, xi: torch.Tensor | None, nu: torch.Tensor,
                        max_omega: float, max_nu: float, tol: float = KL_TOL) -> dict[str, torch.Tensor]:
    """Per-condition [M] bool flags of what each dualist constraint did in one update.

    active: its multiplier > 0 (it changed the solution); met: the bound holds to the solver's
    relative tolerance (KL_good <= (1 + tol) chi, KL_bad >= (1 - tol) xi); capped: the multiplier
    is at its cap and the bound still fails (the penalty solution, not a constrained one).
    Constraints that are absent (chi or xi None) are all False.
    """
    M = omega.shape[0]
    no = torch.zeros(M, dtype=torch.bool)
    out = {}
    for name, kl, bound, mult, cap, sign in (("good", kl_good, chi, omega, max_omega, 1.0),
                                             ("bad", kl_bad, xi, nu, max_nu, -1.0)):
        if bound is None:
            out.update({f"{name}_active": no, f"{name}_met": no, f"{name}_capped": no})
            continue
        kl, bound, mult = (v.detach().cpu().to(torch.float64) for v in (kl, bound, mult))
        met = (kl <= (1 + tol) * bound) if sign > 0 else (kl >= (1 - tol) * bound)
        out[f"{name}_active"] = mult > 0
        out[f"{name}_met"] = met
        out[f"{name}_capped"] = (mult >= cap * (1 - 1e-9)) & ~met
    return out


def constraint_scales(local: LinearGaussianPolicy, q: LinearGaussianPolicy,
                      dynamics: LinearGaussianDynamics) -> dict[str, torch.Tensor]:
    """KL(p || q) [M] split into where its size comes from (sums over t of the pieces of
    dgps.lqg.kl.kl_pieces, p = `local`): "covariance" 0.5 (tr(C_q^-1 C_p) - dU + log det C_q -
    log det C_p), which no change of p's mean can remove; "mean" 0.5 m' C_q^-1 m with m the
    difference of the means at p's mean state; "feedback" 0.5 tr(C_q^-1 dK S_x dK') from p's
    state spread; and "total".
    """
    mu_x, S_x = state_marginals(local.K, local.k, local.cov, dynamics)
    p = kl_pieces(local.K, local.k, local.cov, local.logdet, mu_x, S_x, q)
    parts = {"covariance": 0.5 * (p["tr_cov"] - local.dU + p["logdet_q"] - local.logdet).sum(-1),
             "mean": 0.5 * p["mean"].sum(-1), "feedback": 0.5 * p["feedback"].sum(-1)}
    parts["total"] = parts["covariance"] + parts["mean"] + parts["feedback"]
    return parts
