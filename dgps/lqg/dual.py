"""Batched dual solver for the dualist LQG update (paper eqs. 6-12, docs/design.md sections 3.6-3.7).

Problem, per condition m:  min_p E_p[sum l]  s.t.  KL(p||prior) <= eps,  KL(p||good) <= chi,
KL(p||bad) >= xi, with multipliers eta >= 0, 0 <= omega <= max_omega, 0 <= nu <= max_nu. For given
multipliers the Lagrangian minimizer is the max-entropy LQG solution of the augmented cost
(backward.py); the dual function
    g(eta, omega, nu) = E_p[l] + eta (KL_prior - eps) + omega (KL_good - chi) + nu (xi - KL_bad)
is concave with gradient (KL_prior - eps, KL_good - chi, xi - KL_bad).

Algorithm (every step evaluates many candidates in one batched sweep; `n_passes` counts sweeps):
0. Warm pair (when omega_init / nu_init are given, with good or bad). With search="newton" (the
   default) it is step 2's second start (below). With search="zoom": the eta-search of step 1 at
   the previous iteration's (omega, nu), clipped to the box (first bracket +-`warm_eta_decades`
   around eta_init, `n_eta_warm` candidates a sweep). A condition whose pair is feasible
   with complementary slackness (a KKT point of the concave dual: optimal), or, with
   infeasible="cap", usable, infeasible and at the box KKT conditions (the box maximizer, where
   the zoom below would stop too), is done; steps 1-3 run for the others only. In the authors'
   regime (chi unreachable, omega at its cap, nu at 0 every iteration) this replaces the ~60
   candidates of step 1 and the ~160 of the zoom by one eta-search.
1. eta-search (the MDGPS update). KL_prior is non-increasing in eta (concavity of g in eta). Each
   sweep evaluates E candidates per (condition, (omega, nu) pair) in a log-eta bracket: the first
   sweep a log-spaced grid (full range [min_eta, max_eta], or +-3 decades around the warm start),
   later sweeps E points around the regula-falsi root of log KL vs log eta inside the bracket,
   or, when the bracket's lower end failed (no KL there), E points extrapolated from its upper
   end at log-log slopes -2 ... -3.
   A pair is converged when some candidate has |KL_prior - eps| <= kl_tol * eps, or when
   eta = min_eta already gives KL_prior <= eps (slack: eta stays at its lower bound). A candidate
   with a non-PD Q_uu or D <= 0 counts as KL = inf (eta too small).
   With `plain_eta` (the caller solved this eta-only problem already) step 1 is one candidate per
   condition at it, trusted only where it meets eps.
2. If good/bad are given and the eta-only solution violates KL_good <= chi or KL_bad >= xi:
   search="newton": Newton steps on the KKT conditions of the dual in v = (log D, omega, nu), from
   the eta-only point and the warm pair (comment above NEWTON_STEPS); a condition is done once its
   point passes the checks below (feasible to kl_tol with complementary slackness, or with
   infeasible="cap" the box KKT conditions); one that is not certified within NEWTON_MAX_SWEEPS
   goes to the zoom. search="zoom", and those conditions: a zooming grid over (omega, nu) in zoom
   coordinates u in [0, 1] per multiplier (multiplier
   s (exp(u log(1 + cap / s)) - 1), s = ZOOM_FLOOR cap: geometric from 1e-6 cap up to the cap,
   exactly 0 and the cap at the ends): each round evaluates a `grid` x `grid` set of pairs
   (default 3 x 3, the box corners and centre; `grid` x 1 / 1 x `grid` when only one of good/bad
   is given) spanning the current box, each pair with its own eta-search (step 1 with
   `n_eta_pair` candidates, first bracket +-`pair_eta_decades` around a predicted eta: the best eta so far shifted to keep
   D = eta + omega - nu unchanged; a pair already searched to convergence, such as step 1's
   (0, 0), is taken from a per-condition cache). The profile dual h(omega, nu) = max_eta g is
   concave; the box is re-centred on the usable pair of largest h and its half-width halved
   (round 1 spans [0, max_omega] x [0, max_nu]; the centre, the best pair so far, is among the
   next round's points unless the box is clipped at 0 or the cap). Among all evaluated pairs whose three
   constraints hold to kl_tol (relative), the one with the largest h is kept (frozen once the
   condition is done). A condition is done when that pair satisfies the KKT conditions to
   tolerance (each of omega, nu at 0 or with its constraint active within kl_tol);
   rounds stop when all are done or after max_rounds.
3. Infeasible (no candidate satisfies all three): fall back deterministically, logged, per
   condition: drop the bad constraint (xi) and solve again (fallback "drop_bad"); if that is still
   infeasible, drop the good constraint too (fallback "drop_good_bad": the plain MDGPS solution of
   step 1). `feasible` is False for such conditions and `fallback` names the step used.
   With infeasible="cap" the condition instead keeps the usable pair of largest profile dual
   found in step 2 (omega and nu pushed towards their caps by the violated constraints, eta
   re-solved for the eps bound): fallback "capped", the penalty solution that the authors'
   projected dual ascent reaches when the bounds cannot be met.
   When KL_prior > eps even at max_eta (an eps the fitted models cannot reach at all), the
   eta-search stops sweeping (its bracket could only repeat max_eta) and the condition skips
   step 2: at that eta, omega and nu change D by less than rounding, so no pair can meet eps
   either. It gets the fallback the zoom would have ended in (omega = nu = 0, eta from step
   1), status "infeasible"; only the wasted sweeps are gone.
4. One final sweep at the chosen multipliers returns the policy and its exact KLs.

Missing good or bad: its multiplier is fixed at 0 and its KL reported as 0.
Warm start: `eta_init` (the previous iteration's eta) narrows the first eta bracket to +-3 decades;
`omega_init` / `nu_init` are only ever accepted with a certificate (step 0), otherwise omega and
nu are searched over their whole box, so a stale pair cannot stick.
Per-condition results do not depend on the other conditions of the batch (frozen once converged),
so a batched call equals calls one condition at a time.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from types import SimpleNamespace

import torch

from dgps.lqg.backends import resolve_backend, sweep_backend
from dgps.lqg.forward import check_pair
from dgps.lqg.sweep import MULTIPLIER_ORDERS
from dgps.lqg.types import LinearGaussianDynamics, LinearGaussianPolicy, QuadraticCost

__all__ = ["dualist_update", "DualistResult", "evaluate_multipliers", "KL_TOL"]

# relative tolerance of every constraint (eps, chi, xi) unless a caller passes another kl_tol;
# a bound within it of what the update already reaches counts as met (docs/design.md 3.10)
KL_TOL = 0.1

log = logging.getLogger(__name__)

FALLBACKS = ("none", "drop_bad", "drop_good_bad", "capped")


@dataclass
class DualistResult:
    """Per-condition result of `dualist_update` (all tensors [M] unless stated).

    kl_good / kl_bad are zeros when good / bad is not given. `fallback[m]` is one of
    "none", "drop_bad", "drop_good_bad" (infeasible="relax") or "capped" (infeasible="cap");
    `feasible[m]` is False whenever a fallback was used.
    `status[m]` says how the solution was reached. n_passes: sequential batched sweeps.
    """

    policy: LinearGaussianPolicy
    eta: torch.Tensor
    omega: torch.Tensor
    nu: torch.Tensor
    kl_prior: torch.Tensor
    kl_good: torch.Tensor
    kl_bad: torch.Tensor
    expected_cost: torch.Tensor
    feasible: torch.Tensor
    n_passes: int
    n_candidates: int = 0  # LQG passes in all sweeps together (candidates x sweeps)
    fallback: list[str] = field(default_factory=list)
    status: list[str] = field(default_factory=list)
    ok: torch.Tensor | None = None  # backward pass succeeded at the chosen multipliers
    # (eta, omega, nu) [M] the solver hands to the next iteration where they are not the ones
    # above (the authors' scheme, dgps.lqg.dual_reference.authors_update: one Adam step further)
    next_multipliers: tuple | None = None

    @property
    def warm_start(self) -> tuple:
        """(eta, omega, nu) [M] for the next iteration's warm start."""
        return self.next_multipliers if self.next_multipliers is not None else (self.eta, self.omega, self.nu)


class _Problem:
    """The fixed data of one update for a subset of conditions, and its sweep.

    `sweep` is a `dgps.lqg.sweep.SweepBackend` picked by `backend` (dgps.lqg.backends): "torch"
    the batched torch reference (backward.py, forward.py, kl.py), "warp" the fused kernel
    (fused.py), whose root arrays are shared by the subsets made by `select` (candidates carry
    their root condition index).
    """

    def __init__(self, dyn, cost, prior, good, bad, eps, chi, xi, backend: str = "torch",
                 multiplier_order: str = "paper", cost_good=None, cost_bad=None):
        self.dyn, self.cost, self.prior, self.good, self.bad = dyn, cost, prior, good, bad
        self.eps, self.chi, self.xi = eps, chi, xi
        # the g and b of the augmented cost (`dgps.lqg.sweep.multiplier_roles`): the constraints'
        # own, or (multiplier_order "authors") the cost-only g / b that nu / omega weigh there
        self.multiplier_order = multiplier_order
        self.pull = good if good is not None else cost_good
        self.push = bad if bad is not None else cost_bad
        self.counter = [0]  # sweeps, shared with the subsets made by `select`
        self.candidates = [0]  # candidate evaluations (LQG passes), shared likewise
        self._root_idx = torch.arange(dyn.M, device=dyn.F.device)
        self._ref_cols = {"good": 1 if self.pull is not None else None,
                          "bad": (2 if self.pull is not None else 1) if self.push is not None else None}
        # the callers resolve "auto" (`resolve_backend`); any other name is the torch sweep
        self.sweep = sweep_backend(backend if backend in ("warp", "warp_tiles") else "torch")(self)

    @property
    def backend(self) -> str:
        return self.sweep.name

    def select(self, idx: torch.Tensor, drop_bad: bool = False) -> "_Problem":
        s = lambda o: None if o is None else o.select(idx)  # noqa: E731
        out = object.__new__(_Problem)
        out.dyn, out.cost, out.prior, out.good = s(self.dyn), s(self.cost), s(self.prior), s(self.good)
        out.bad = None if drop_bad else s(self.bad)
        out.multiplier_order, out.pull = self.multiplier_order, s(self.pull)
        # without xi, nu = 0: the paper's -nu P(b) term goes; the authors' omega still weighs b
        out.push = None if (drop_bad and self.multiplier_order == "paper") else s(self.push)
        out.eps = self.eps[idx]
        out.chi = None if self.chi is None else self.chi[idx]
        out.xi = None if (self.xi is None or drop_bad) else self.xi[idx]
        out._root_idx = self._root_idx[idx]
        out._ref_cols = self._ref_cols
        out.counter, out.candidates = self.counter, self.candidates
        out.sweep = self.sweep.for_subset(out)
        return out

    def evaluate(self, eta, omega, nu, want_policy: bool = True, max_candidates: int = 0,
                 rows: torch.Tensor | None = None):
        """One sweep for multipliers [R, C] of the conditions `rows` (long [R]; default all M).
        Returns (dict of [R, C] tensors, BatchedPolicy or None). With max_candidates > 0 the rows
        are processed in consecutive chunks of at most that many candidates (bounded memory;
        still one logical sweep)."""
        self.counter[0] += 1
        R, C = eta.shape
        self.candidates[0] += R * C
        if rows is None:
            rows = torch.arange(R, device=eta.device)
        step = R if max_candidates <= 0 else max(1, max_candidates // C)
        if step >= R:
            return self._evaluate(eta, omega, nu, rows, want_policy)
        parts = [self._evaluate(eta[a:a + step], omega[a:a + step], nu[a:a + step],
                                rows[a:a + step], False)[0] for a in range(0, R, step)]
        out = {n: torch.cat([p[n] for p in parts]) for n in parts[0]}
        return out, None

    def _evaluate(self, eta, omega, nu, rows: torch.Tensor, want_policy: bool):
        out, bp = self.sweep(self, eta, omega, nu, rows, want_policy)
        ok = out["ok"]
        dual = out["cost"] + eta * (out["kl_prior"] - self.eps[rows, None])
        if self.good is not None:
            dual = dual + omega * (out["kl_good"] - self.chi[rows, None])
        if self.bad is not None:
            dual = dual + nu * (self.xi[rows, None] - out["kl_bad"])
        out["dual"] = torch.where(ok, dual, torch.full_like(dual, -math.inf))
        return out, bp


def _eta_search(prob: _Problem, omega, nu, lo, hi, opt, first_uniform: bool = True,
                active: torch.Tensor | None = None):
    """Per (condition, pair) eta-search, pairs [M, P]; lo/hi log-eta brackets [M, P].

    Only unconverged pairs are evaluated in a sweep (a converged pair's result is frozen), and
    pairs with active [M, P] False are skipped altogether (their results are not usable).
    Returns dict of [M, P] tensors for the chosen eta of each pair: log_eta, kl_*, cost, dual,
    ok (a usable candidate was found), converged, out_of_reach (KL > eps, or no usable
    candidate, even at max_eta: no eta meets the prior bound; such a pair stops being swept,
    since its bracket can only repeat max_eta; its result is what the remaining sweeps would
    have left: none usable, log_eta the first bracket's upper end).
    """
    M, P = omega.shape
    E = opt["n_eta"]
    eps = prob.eps[:, None]
    tol = opt["kl_tol"]
    lmin, lmax = math.log(opt["min_eta"]), math.log(opt["max_eta"])
    dt, dev = omega.dtype, omega.device
    inf = torch.full((M, P), math.inf, dtype=dt, device=dev)
    # bracket state: lo has KL > eps (or failed: KL = inf), hi has KL <= eps
    lo_x, lo_kl, hi_x, hi_kl = lo.clone(), inf.clone(), hi.clone(), inf.clone()
    have_lo = torch.zeros(M, P, dtype=torch.bool, device=dev)
    have_hi = torch.zeros_like(have_lo)
    names = ("kl_prior", "kl_good", "kl_bad", "cost", "dual")
    best = {n: torch.zeros(M, P, dtype=dt, device=dev) for n in names}
    best_x = hi.clone()
    best_err = inf.clone()
    hi_stats = {n: torch.zeros(M, P, dtype=dt, device=dev) for n in names}
    conv = torch.zeros(M, P, dtype=torch.bool, device=dev) if active is None else ~active
    skipped = conv.clone()
    reach = torch.zeros_like(conv)  # out of reach: KL > eps at max_eta
    frac = torch.linspace(0.0, 1.0, E, dtype=dt, device=dev)
    unif = torch.full((M, P), first_uniform, dtype=torch.bool, device=dev)
    for sweep in range(opt["max_eta_sweeps"]):
        a, b = lo_x.unsqueeze(-1), hi_x.unsqueeze(-1)
        x_unif = a + (b - a) * frac
        w = b - a
        # regula falsi in (log eta, log KL) when both ends are finite, else bisection grid
        lk_lo = torch.log(lo_kl.clamp_min(1e-300)).unsqueeze(-1)
        lk_hi = torch.log(hi_kl.clamp_min(1e-300)).unsqueeze(-1)
        le = torch.log(eps.clamp_min(1e-300)).unsqueeze(-1)
        finite = torch.isfinite(lo_kl).unsqueeze(-1) & (hi_kl > 0).unsqueeze(-1) & (
            lk_lo > lk_hi)
        r = torch.where(finite, (lk_lo - le) / (lk_lo - lk_hi).clamp_min(1e-300),
                        torch.full_like(a, 0.5))
        r = r.clamp(0.1, 0.9)
        spread = torch.where(finite, torch.full_like(a, 0.08), torch.full_like(a, 0.4))
        off = (frac - 0.5) * 2 * spread  # [-spread, spread]
        x = a + w * (r + off).clamp(0.02, 0.98)
        # only the upper end has a KL (the lower one failed: Q_uu not PD, as for a pair with
        # nu > 0 below its eta): extrapolate from it. KL falls like eta^-2 for large eta and
        # faster towards the failure, so the root lies at slope -2 ... -3 in log-log; the
        # candidates span that range (inside the bracket) instead of bisecting it
        one_sided = ~torch.isfinite(lo_kl).unsqueeze(-1) & have_hi.unsqueeze(-1) & (
            hi_kl > 0).unsqueeze(-1) & (lk_hi < le)
        slope = 2.0 + frac  # 2 ... 3
        x_ext = b - (le - lk_hi) / slope
        x_ext = torch.minimum(torch.maximum(x_ext, a + 0.02 * w), b - 0.02 * w)
        x = torch.where(one_sided, x_ext, x)
        x = torch.where(unif.unsqueeze(-1), x_unif, x)
        ev = _evaluate_pairs(prob, x, omega, nu, ~conv & ~reach, opt["max_candidates"])
        kl = torch.where(ev["ok"], ev["kl_prior"], torch.full_like(x, math.inf))
        above = kl > eps.unsqueeze(-1)
        # new lo: largest x with KL > eps; new hi: smallest x with KL <= eps
        xa = torch.where(above, x, torch.full_like(x, -math.inf)).max(-1)
        xb = torch.where(~above, x, torch.full_like(x, math.inf)).min(-1)
        upd_lo = torch.isfinite(xa.values) & (~have_lo | (xa.values > lo_x))
        upd_hi = torch.isfinite(xb.values) & (~have_hi | (xb.values < hi_x))
        lo_x = torch.where(upd_lo, xa.values, lo_x)
        lo_kl = torch.where(upd_lo, kl.gather(-1, xa.indices[..., None]).squeeze(-1), lo_kl)
        hi_x = torch.where(upd_hi, xb.values, hi_x)
        hi_kl = torch.where(upd_hi, kl.gather(-1, xb.indices[..., None]).squeeze(-1), hi_kl)
        for n in names:
            hv = ev[n].gather(-1, xb.indices[..., None]).squeeze(-1)
            hi_stats[n] = torch.where(upd_hi, hv, hi_stats[n])
        have_lo |= upd_lo
        have_hi |= upd_hi
        # accepted candidates: |KL - eps| <= tol eps, or eta at its floor with KL <= eps
        err = (kl - eps.unsqueeze(-1)).abs()
        at_floor = (x <= lmin + 1e-9) & ~above
        err = torch.where(at_floor, torch.zeros_like(err), err)
        acc = (err <= tol * eps.unsqueeze(-1)) & ev["ok"]
        err = torch.where(acc, err, torch.full_like(err, math.inf))
        e_min = err.min(-1)
        better = (e_min.values < best_err) & ~conv & ~reach  # frozen once converged: per-pair results
        # do not depend on how long other pairs of the batch keep the loop running
        best_err = torch.where(better, e_min.values, best_err)
        best_x = torch.where(better, x.gather(-1, e_min.indices[..., None]).squeeze(-1), best_x)
        for n in names:
            bv = ev[n].gather(-1, e_min.indices[..., None]).squeeze(-1)
            best[n] = torch.where(better, bv, best[n])
        conv |= torch.isfinite(best_err)
        reach |= ~conv & ~have_hi & have_lo & (lo_x >= lmax - 1e-9)
        # root outside the bracket: move past the evaluated end, 4x wider, within the bounds
        no_hi = ~have_hi & ~conv
        no_lo = ~have_lo & ~conv
        width = (hi_x - lo_x).clamp(min=math.log(10.0))
        new_lo = torch.where(no_hi, hi_x, (lo_x - 4 * width).clamp(min=lmin))
        new_hi = torch.where(no_hi, (hi_x + 4 * width).clamp(max=lmax), lo_x)
        lo_x = torch.where(no_hi | no_lo, new_lo, lo_x)
        hi_x = torch.where(no_hi | no_lo, new_hi, hi_x)
        if bool((conv | reach).all()):
            break
        unif = no_hi | no_lo  # re-grid uniformly on a widened bracket
    # unconverged pairs: use the smallest eta known to satisfy KL <= eps (feasible for the prior)
    use_hi = ~conv & have_hi
    out = {n: torch.where(use_hi, hi_stats[n], best[n]) for n in names}
    out["log_eta"] = torch.where(use_hi, hi_x, best_x)
    out["ok"] = (conv | have_hi) & ~skipped
    out["converged"] = conv & ~skipped
    out["out_of_reach"] = reach & ~skipped
    out["dual"] = torch.where(out["ok"], out["dual"], torch.full_like(out["dual"], -math.inf))
    return out


def _evaluate_pairs(prob: _Problem, x, omega, nu, live, max_candidates: int) -> dict:
    """Sweep the eta candidates x [M, P, E] (log eta) of the pairs with live [M, P] True; the
    others get ok False and zero statistics. Returns dict of [M, P, E] tensors."""
    M, P, E = x.shape
    mi, pi = torch.nonzero(live, as_tuple=True)
    if mi.numel() == 0:
        z = torch.zeros(M, P, E, dtype=x.dtype, device=x.device)
        return {"kl_prior": z, "kl_good": z, "kl_bad": z, "cost": z, "ok": z.bool(),
                "dual": torch.full_like(z, -math.inf)}
    ev, _ = prob.evaluate(x[mi, pi].exp(), omega[mi, pi, None].expand(-1, E),
                          nu[mi, pi, None].expand(-1, E), want_policy=False,
                          max_candidates=max_candidates, rows=mi)
    out = {}
    for n, v in ev.items():
        full = torch.zeros(M, P, E, dtype=v.dtype, device=v.device)
        if n == "dual":
            full.fill_(-math.inf)
        full[mi, pi] = v
        out[n] = full
    return out


def _concat_results(parts: list[DualistResult]) -> DualistResult:
    """One result of consecutive blocks of conditions (sweeps and candidates add up)."""
    cat = lambda n: torch.cat([getattr(p, n) for p in parts])  # noqa: E731
    pol = LinearGaussianPolicy(*(torch.cat([getattr(p.policy, n) for p in parts])
                                 for n in ("K", "k", "cov")), validate=False,
                               chol=torch.cat([p.policy.chol for p in parts]),
                               inv_cov=torch.cat([p.policy.inv_cov for p in parts]))
    return DualistResult(policy=pol, **{n: cat(n) for n in (
        "eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad", "expected_cost", "feasible", "ok")},
        n_passes=sum(p.n_passes for p in parts), n_candidates=sum(p.n_candidates for p in parts),
        fallback=[f for p in parts for f in p.fallback], status=[s for p in parts for s in p.status])


def _as_bound(v, M: int, name: str, like: torch.Tensor) -> torch.Tensor:
    t = torch.as_tensor(v, dtype=like.dtype, device=like.device)
    if t.dim() == 0:
        t = t.expand(M)
    if t.shape != (M,):
        raise ValueError(f"{name}: expected a float or a tensor of shape [M] = [{M}], got "
                         f"{list(t.shape)}")
    if not bool(torch.isfinite(t).all()) or bool((t < 0).any()):
        raise ValueError(f"{name}: must be finite and >= 0")
    return t.clone()


def _feasible(ev, prob: _Problem, tol: float) -> torch.Tensor:
    eps = prob.eps[:, None]
    f = ev["ok"] & (ev["kl_prior"] <= eps * (1 + tol))
    if prob.good is not None:
        f &= ev["kl_good"] <= prob.chi[:, None] * (1 + tol)
    if prob.bad is not None:
        f &= ev["kl_bad"] >= prob.xi[:, None] * (1 - tol)
    return f


# Step 2 searches each multiplier in a coordinate u in [0, 1] with multiplier
# s (exp(u log(1 + cap / s)) - 1), s = ZOOM_FLOOR cap: 0 at u = 0, the cap at u = 1, and the
# same relative resolution from s up to the cap. On the multiplier itself the halved box could
# not resolve anything below cap / 2^max_rounds (39 at the mild bounds' cap 1e4 after 8 rounds,
# where the optimum often lies below it): the constraint then overshot at that grid point
# (planar3 B-MDGPS: median KL(p || b) = 1.19 xi), and a feasible bound whose multiplier lay
# below it was reported infeasible.
ZOOM_FLOOR = 1e-6


def _multiplier(u: torch.Tensor, cap: float) -> torch.Tensor:
    """Multiplier of zoom coordinate u in [0, 1] (comment above ZOOM_FLOOR); exactly 0 and cap at
    the ends, so the box KKT tests at the cap hold."""
    if cap <= 0:
        return torch.zeros_like(u)
    s = ZOOM_FLOOR * cap
    m = s * torch.expm1(u * math.log1p(cap / s))
    return torch.where(u >= 1, torch.full_like(u, cap), m.clamp(0.0, cap))


def _grid(center, half, cap, n):
    """n points spanning [center - half, center + half] clipped to [0, cap]: [m, n]."""
    lo = (center - half).clamp(min=0.0)
    hi = (center + half).clamp(max=cap)
    if n == 1:
        return torch.zeros_like(center)[:, None]
    frac = torch.linspace(0, 1, n, dtype=center.dtype, device=center.device)
    return lo[:, None] + (hi - lo)[:, None] * frac


_PAIR_KEYS = ("log_eta", "kl_prior", "kl_good", "kl_bad", "cost", "dual", "ok", "converged",
              "out_of_reach")


class _PairCache:
    """Converged eta-searches of (omega, nu) pairs per condition, so that a pair the zoom meets
    again (the eta-only pair (0, 0) as round 1's corner, a corner shared by two rounds' grids)
    is not searched twice. Lookups and the results are per condition: a condition's result
    still does not depend on the others of the batch."""

    def __init__(self, m: int, like: torch.Tensor):
        self.w = like.new_zeros(m, 0)
        self.n = like.new_zeros(m, 0)
        self.vals = {k: like.new_zeros(m, 0, dtype=torch.bool if k in ("ok", "converged",
                                                                       "out_of_reach") else None)
                     for k in _PAIR_KEYS}

    def add(self, omega, nu, r: dict, keep: torch.Tensor) -> None:
        """Append pairs [m, P] whose search converged and keep [m, P] allows."""
        keep = keep & r["ok"] & r["converged"]
        self.w = torch.cat([self.w, omega], 1)
        self.n = torch.cat([self.n, nu], 1)
        for k in _PAIR_KEYS:
            v = r[k] if k != "ok" else keep
            self.vals[k] = torch.cat([self.vals[k], v], 1)

    def lookup(self, omega, nu):
        """(hit [m, P] bool, index [m, P] into the cache) of pairs [m, P] already searched."""
        match = ((omega[:, :, None] == self.w[:, None, :]) & (nu[:, :, None] == self.n[:, None, :])
                 & self.vals["ok"][:, None, :])
        if match.shape[-1] == 0:
            return match.any(-1), torch.zeros_like(omega, dtype=torch.long)
        return match.any(-1), match.to(torch.int8).argmax(-1)

    def fill(self, r: dict, hit, idx) -> dict:
        """The search results r [m, P] with the cached ones where hit."""
        if self.w.shape[1] == 0:
            return r
        return {k: torch.where(hit, self.vals[k].gather(1, idx), v) if k in self.vals else v
                for k, v in r.items()}


def _zoom(prob: _Problem, log_eta0: torch.Tensor, opt, known: dict | None = None) -> dict:
    """Step 2 of the module docstring on a subset of m conditions; returns [m] tensors.
    known: step 1's eta-only search of these conditions (dict of [m] tensors), the pair (0, 0)."""
    m = prob.eps.shape[0]
    dt, dev = prob.eps.dtype, prob.eps.device
    tol = opt["kl_tol"]
    use_g, use_b = prob.good is not None, prob.bad is not None
    cap_w = opt["max_omega"] if use_g else 0.0
    cap_n = opt["max_nu"] if use_b else 0.0
    nw = opt["grid"] if use_g else 1
    nn = opt["grid"] if use_b else 1
    # box centre and half-width in zoom coordinates (u in [0, 1], _multiplier)
    cw = torch.full((m,), 0.5, dtype=dt, device=dev)
    cn = torch.full((m,), 0.5, dtype=dt, device=dev)
    hw, hn = 0.5, 0.5
    best = {"dual": torch.full((m,), -math.inf, dtype=dt, device=dev)}
    for n in ("log_eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad"):
        best[n] = torch.zeros(m, dtype=dt, device=dev)
    found = torch.zeros(m, dtype=torch.bool, device=dev)
    done = torch.zeros_like(found)
    # the usable pair of largest profile dual, feasible or not: the box maximizer of the dual,
    # used by the "cap" fallback when no pair is feasible
    any_best = {n: torch.zeros(m, dtype=dt, device=dev)
                for n in ("log_eta", "omega", "nu", "kl_good", "kl_bad")}
    any_best["dual"] = torch.full((m,), -math.inf, dtype=dt, device=dev)
    center_eta = log_eta0.clone()
    ref_w = torch.zeros_like(cw)  # (omega, nu) at which center_eta was found
    ref_n = torch.zeros_like(cn)
    span = opt["pair_eta_decades"] * math.log(10.0)
    cache = _PairCache(m, prob.eps)
    if known is not None:
        z = torch.zeros(m, 1, dtype=dt, device=dev)
        cache.add(z, z, {k: known[k][:, None] for k in _PAIR_KEYS},
                  torch.ones_like(z, dtype=torch.bool))
    for _ in range(opt["max_rounds"]):
        Wu = _grid(cw, hw, 1.0, nw)  # [m, nw] zoom coordinates
        Nu = _grid(cn, hn, 1.0, nn)
        uw = Wu[:, :, None].expand(m, nw, nn).reshape(m, nw * nn)
        un = Nu[:, None, :].expand(m, nw, nn).reshape(m, nw * nn)
        omega, nu = _multiplier(uw, cap_w), _multiplier(un, cap_n)
        # predicted eta of each pair: keep D (eta + omega - nu; with the authors' order
        # eta + nu - omega) of the reference point
        e_ref = center_eta.exp()[:, None]
        if prob.multiplier_order == "paper":
            guess = (e_ref + (nu - ref_n[:, None]) - (omega - ref_w[:, None])).clamp(min=0.1 * e_ref)
        else:
            guess = (e_ref - (nu - ref_n[:, None]) + (omega - ref_w[:, None])).clamp(min=0.1 * e_ref)
        lo = (guess.log() - span).clamp(min=math.log(opt["min_eta"]))
        hi = (guess.log() + span).clamp(max=math.log(opt["max_eta"]))
        o = dict(opt, n_eta=opt["n_eta_pair"])
        hit, idx = cache.lookup(omega, nu)
        live = ~done[:, None].expand_as(omega)
        r = cache.fill(_eta_search(prob, omega, nu, lo, hi, o, active=live & ~hit), hit, idx)
        cache.add(omega, nu, r, live & ~hit)
        feas = _feasible(r, prob, tol)
        h = torch.where(feas, r["dual"], torch.full_like(r["dual"], -math.inf))
        j = h.argmax(-1, keepdim=True)
        hb = h.gather(-1, j).squeeze(-1)
        better = torch.isfinite(hb) & (hb > best["dual"]) & ~done  # frozen once done
        vals = {"log_eta": r["log_eta"], "omega": omega, "nu": nu, "kl_prior": r["kl_prior"],
                "kl_good": r["kl_good"], "kl_bad": r["kl_bad"], "dual": r["dual"]}
        for n, v in vals.items():
            best[n] = torch.where(better, v.gather(-1, j).squeeze(-1), best[n])
        found |= better
        # re-centre on the largest profile dual among usable pairs (feasible or not), halve the box
        hall = torch.where(r["ok"], r["dual"], torch.full_like(r["dual"], -math.inf))
        ja = hall.argmax(-1, keepdim=True)
        ha = hall.gather(-1, ja).squeeze(-1)
        up = torch.isfinite(ha) & (ha > any_best["dual"]) & ~done  # frozen once done
        for n, v in (("log_eta", r["log_eta"]), ("omega", omega), ("nu", nu), ("dual", hall),
                     ("kl_good", r["kl_good"]), ("kl_bad", r["kl_bad"])):
            any_best[n] = torch.where(up, v.gather(-1, ja).squeeze(-1), any_best[n])
        cw, cn = uw.gather(-1, ja).squeeze(-1), un.gather(-1, ja).squeeze(-1)
        okj = r["ok"].gather(-1, ja).squeeze(-1)
        center_eta = torch.where(okj, r["log_eta"].gather(-1, ja).squeeze(-1), center_eta)
        ref_w = torch.where(okj, omega.gather(-1, ja).squeeze(-1), ref_w)
        ref_n = torch.where(okj, nu.gather(-1, ja).squeeze(-1), ref_n)
        hw, hn = hw / 2, hn / 2
        done |= found & _kkt(best, prob, cap_w, cap_n, tol)
        if opt.get("infeasible") == "cap":  # nothing feasible, but the box-constrained dual is solved
            done |= ~found & _box_kkt(any_best, prob, cap_w, cap_n, tol)
        if bool(done.all()):
            break
    best["found"] = found
    best["any"] = any_best
    return best


# Step 2 by Newton's method (search="newton", the default): the KKT conditions of the concave dual
# as a root problem in v = (log D, omega, nu), D = eta + omega - nu (eta + nu - omega in the
# authors' order), the weight of the policy's entropy in the augmented cost. F(v) = (log
# KL_prior/eps, log KL_good/chi, log xi/KL_bad): each component is positive where its multiplier
# should grow (the sign of the dual's gradient) and zero at an active constraint. Both choices make
# F nearly linear where the multipliers themselves do not: KL_prior falls like D^-2, and moving nu
# at fixed D keeps the augmented cost's curvature, where at fixed eta it removes it (nu -> eta
# leaves Q_uu singular; on bench.lqg's problem F grew 15-fold over the first 0.05 of nu). Each sweep
# evaluates, per condition, Newton's step (over the coordinates not held at a bound) at
# NEWTON_STEPS times its length and the raised multipliers at their caps; forward differences
# (NEWTON_FD; relative to D for omega and nu) at the full step give the Jacobian there, and a
# point kept instead gets Broyden's update of the last one. The point of least projected residual
# is kept; a sweep that keeps nothing is retried with steps a tenth as long, three times at most.
# A condition is done once its point passes the zoom's checks (`_feasible`, `_kkt`, KL_prior within
# tol of eps; with infeasible="cap" `_box_kkt`) and is a tight root (residual below NEWTON_TIGHT
# tol) or converging slowly. One that is not certified after NEWTON_MAX_SWEEPS, or whose eta would
# leave [min_eta, max_eta] (a prior bound slack at min_eta), goes to the zoom, so the result is
# never less certain than the zoom's.
NEWTON_STEPS = (1.0, 0.4, 2.5)  # multiples of Newton's step
NEWTON_FD = 1e-5
NEWTON_MAX_SWEEPS = 16  # 10 sent one more planar3 solve in 8 to the zoom (31 sweeps against 16)
NEWTON_TIGHT = 0.25


def _kkt_residual(F: torch.Tensor, v: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor):
    """Projected KKT residual [..., 3] of F at v within the box [lo, hi]: F inside, only the
    part of F that points into the box at a bound (a multiplier at 0 whose constraint holds
    has no residual). Also returns the fixed mask (at a bound, F pointing out)."""
    at_lo, at_hi = v <= lo, v >= hi
    fixed = (at_lo & (F <= 0)) | (at_hi & (F >= 0))
    return torch.where(fixed, torch.zeros_like(F), F), fixed


def _newton_residual(ev: dict, prob: "_Problem") -> torch.Tensor:
    """F [..., 3] of a sweep's statistics [R, C] (zero for a constraint that is not given)."""
    tiny = 1e-300
    rows = ev["rows"]
    f_eta = torch.log(ev["kl_prior"].clamp_min(tiny) / prob.eps[rows, None])
    z = torch.zeros_like(f_eta)
    f_w = z if prob.good is None else torch.log(ev["kl_good"].clamp_min(tiny) / prob.chi[rows, None])
    f_n = z if prob.bad is None else torch.log(prob.xi[rows, None] / ev["kl_bad"].clamp_min(tiny))
    return torch.stack([f_eta, f_w, f_n], -1)


def _newton(prob: "_Problem", log_eta0: torch.Tensor, opt, start: tuple | None = None) -> dict:
    """Step 2 by Newton's method (comment above NEWTON_STEPS) on a subset of m conditions, from
    the eta-only solution log_eta0 [m]. Returns [m] tensors like `_zoom`, plus "done" (certified:
    found, or with infeasible="cap" the box maximizer in "any"); the others are for the zoom."""
    m = prob.eps.shape[0]
    dt, dev = prob.eps.dtype, prob.eps.device
    tol = opt["kl_tol"]
    use = torch.tensor([True, prob.good is not None, prob.bad is not None], device=dev)
    cap_w = opt["max_omega"] if prob.good is not None else 0.0
    cap_n = opt["max_nu"] if prob.bad is not None else 0.0
    lo = torch.tensor([-math.inf, 0.0, 0.0], dtype=dt, device=dev)
    hi = torch.tensor([math.inf, cap_w, cap_n], dtype=dt, device=dev)
    # eta = D - omega + nu (paper), D + omega - nu (authors)
    sign = torch.tensor([-1.0, 1.0] if prob.multiplier_order == "paper" else [1.0, -1.0], dtype=dt, device=dev)
    v = torch.stack([log_eta0, torch.zeros_like(log_eta0), torch.zeros_like(log_eta0)], -1)  # [m, 3]
    v_warm = None
    if start is not None:  # the warm pair (log eta, omega, nu) [m]: its point in v
        le, w, n = start
        v_warm = torch.stack([(le.exp() - sign[0] * w - sign[1] * n).clamp_min(1e-300).log(), w, n], -1)
        v_warm = torch.where(torch.isfinite(v_warm).all(-1, keepdim=True), v_warm, v)  # unusable: the eta-only point
    steps = torch.tensor(NEWTON_STEPS, dtype=dt, device=dev)
    keys = ("kl_prior", "kl_good", "kl_bad", "cost", "dual", "ok")
    best = {n: torch.zeros(m, dtype=dt, device=dev) for n in ("log_eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad")}
    best["dual"] = torch.full((m,), -math.inf, dtype=dt, device=dev)
    found = torch.zeros(m, dtype=torch.bool, device=dev)
    capped = torch.zeros_like(found)
    F = J = None  # at v: [m, 3], [m, 3, 3]
    phi = torch.full((m,), math.inf, dtype=dt, device=dev)
    live = torch.ones(m, dtype=torch.bool, device=dev)
    shrink = torch.ones(m, dtype=dt, device=dev)  # backtracking: the steps' scale after a sweep that did not improve
    eye = torch.eye(3, dtype=dt, device=dev)
    for sweep in range(NEWTON_MAX_SWEEPS + 1):
        rows = torch.nonzero(live).reshape(-1)
        if rows.numel() == 0:
            break
        vr = v[rows]
        if F is None:  # first sweep: the Jacobian at the start (its F too, so that one pass serves)
            pts = vr[:, None, :] if v_warm is None else torch.stack([vr, v_warm[rows]], 1)  # [R, 1 or 2, 3]
        else:
            Fr, Jr = F[rows], J[rows]
            _, fixed = _kkt_residual(Fr, vr, lo, hi)
            fixed = fixed | ~use
            free = (~fixed).to(dt)
            # J_ff d_f = -F_f, fixed rows and columns replaced by the identity (d = 0 there); a
            # small Levenberg damping keeps a near-singular J (a multiplier with no effect) finite
            Jf = Jr * free[:, :, None] * free[:, None, :] + torch.diag_embed(1 - free)
            JtJ = Jf.transpose(1, 2) @ Jf
            damp = 1e-9 * torch.diagonal(JtJ, dim1=1, dim2=2).amax(-1).clamp_min(1e-300)
            d = -torch.linalg.solve(JtJ + damp[:, None, None] * eye,
                                    Jf.transpose(1, 2) @ (Fr * free)[..., None])[..., 0]
            d = torch.nan_to_num(d) * free
            # at most a factor e^3 in D per step (the log-linear model holds only so far)
            d = d * (3.0 / d[:, :1].abs().clamp_min(3.0))
            pts = vr[:, None, :] + (shrink[rows, None] * steps)[:, :, None] * d[:, None, :]
            # and the multipliers that the step raises at their caps, D kept: where a bound cannot
            # be met the optimum is there (the box KKT point), which the steps approach only slowly
            # on the flat dual (F changed by 0.001 per sweep as omega, nu grew 10 % on planar3)
            at_cap = torch.where(d[:, 1:] > 0, hi[1:].expand_as(d[:, 1:]), vr[:, 1:])
            pts = torch.cat([pts, torch.cat([vr[:, :1], at_cap], -1)[:, None, :]], 1)
            pts = torch.maximum(torch.minimum(pts, hi), lo)  # [R, A, 3]
        P = pts.shape[1]
        R = rows.numel()
        # forward differences at sweep 0's starts and later at Newton's full step (the point most
        # often kept): log D by NEWTON_FD, omega and nu by NEWTON_FD D (backwards at the cap).
        # A shorter or longer step that is kept instead gets Broyden's update of the last J
        n_fd = P if F is None else 1
        fd_at = pts[:, :n_fd]
        d_p = fd_at[..., 0].exp()
        h = torch.stack([torch.full_like(d_p, NEWTON_FD), NEWTON_FD * d_p, NEWTON_FD * d_p], -1)
        h = torch.where(fd_at + h > hi, -h, h)
        cand = fd_at[:, :, None, :] + torch.diag_embed(h)  # [R, n_fd, 3, 3]: point + h_j e_j
        flat = torch.cat([pts, cand.reshape(R, 3 * n_fd, 3)], 1)  # [R, P + 3 n_fd, 3]
        eta_f = flat[..., 0].exp() + sign[0] * flat[..., 1] + sign[1] * flat[..., 2]
        inside = (eta_f >= opt["min_eta"]) & (eta_f <= opt["max_eta"])
        ev, _ = prob.evaluate(eta_f.clamp(opt["min_eta"], opt["max_eta"]), flat[..., 1], flat[..., 2],
                              want_policy=False, max_candidates=opt["max_candidates"], rows=rows)
        ev = dict(ev, rows=rows)
        Fall = _newton_residual(ev, prob)
        okall = ev["ok"] & inside
        eta_pts = eta_f[:, :P]
        Fp = Fall[:, :P]  # [R, P, 3]
        Jfd = ((Fall[:, P:].reshape(R, n_fd, 3, 3) - Fp[:, :n_fd, None, :]) / h[..., None]).transpose(-1, -2)
        ok_fd = okall[:, P:].reshape(R, n_fd, 3).all(-1) & torch.isfinite(Jfd).flatten(-2).all(-1)
        Jp, ok_j = Jfd, ok_fd
        if n_fd < P:  # Broyden: J + (dF - J dv) dv^T W / (dv^T W dv), W = diag(1, D^-2, D^-2)
            dv = pts[:, n_fd:] - vr[:, None, :]
            r_ = Fp[:, n_fd:] - Fr[:, None, :] - (Jr[:, None] @ dv[..., None])[..., 0]
            wgt = torch.stack([torch.ones_like(vr[:, 0]), vr[:, 0].exp() ** -2, vr[:, 0].exp() ** -2], -1)[:, None, :]
            den = (dv * dv * wgt).sum(-1)
            Jb = Jr[:, None] + r_[..., :, None] * (dv * wgt)[..., None, :] / den.clamp_min(1e-300)[..., None, None]
            Jp = torch.cat([Jfd, Jb], 1)
            ok_j = torch.cat([ok_fd, (den > 0) & torch.isfinite(Jb).flatten(-2).all(-1)], 1)
        res, _ = _kkt_residual(Fp, pts, lo, hi)
        ph = torch.where(okall[:, :P] & ok_j, (res * use).square().sum(-1), torch.full_like(res[..., 0], math.inf))
        j = ph.argmin(-1)  # [R]
        pick = lambda t: t[torch.arange(rows.numel(), device=dev), j]  # noqa: E731
        ph_j = pick(ph)
        phi_before = phi[rows].clone()
        moved = ph_j < phi_before if F is not None else torch.isfinite(ph_j)
        take = rows[moved]
        if F is None:
            F = torch.zeros(m, 3, dtype=dt, device=dev)
            J = torch.zeros(m, 3, 3, dtype=dt, device=dev)
        v[take], F[take], J[take], phi[take] = pick(pts)[moved], pick(Fp)[moved], pick(Jp)[moved], ph_j[moved]
        stat = {k: pick(ev[k][:, :P]) for k in keys}
        # certification of the (new) point, as the zoom would judge it
        sel = _bounds_view(prob, rows)
        pt = {"omega": v[rows, 1], "nu": v[rows, 2],
              "log_eta": torch.where(moved, pick(eta_pts).clamp_min(opt["min_eta"]).log(), best["log_eta"][rows])}
        for k in ("kl_prior", "kl_good", "kl_bad", "dual", "ok"):
            pt[k] = torch.where(moved, stat[k], best[k][rows] if k in best else torch.zeros_like(stat[k]).bool())
        feas = _feasible({k: pt[k][:, None] for k in ("kl_prior", "kl_good", "kl_bad", "ok")}, sel, tol)[:, 0] & moved
        # eta's own condition, which the zoom's eta-searches meet by construction: KL_prior
        # within tol of eps (eta at its floor is the zoom's case: no candidate below it is inside)
        eta_ok = (pt["kl_prior"] - sel.eps).abs() <= tol * sel.eps
        ok_f = feas & eta_ok & _kkt(pt, sel, cap_w, cap_n, tol)
        ok_c = torch.zeros_like(ok_f)
        if opt.get("infeasible") == "cap":
            ok_c = ~feas & moved & eta_ok & pt["ok"].bool() & _box_kkt(pt, sel, cap_w, cap_n, tol)
        log.debug("newton sweep %d: rows %s, step %s, F %s, v %s, moved %s, certified %s / capped %s", sweep,
                  rows.tolist(), j.tolist(), pick(Fp).tolist(), pick(pts).tolist(), moved.tolist(),
                  ok_f.tolist(), ok_c.tolist())
        for k in ("log_eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad", "dual"):
            best[k][rows] = torch.where(moved, pt[k].to(dt), best[k][rows])
        # the certificate of the current point; the condition stops once it holds and the point
        # is a tight root (NEWTON_TIGHT): a point certified only to tol can still sit at a
        # multiplier of 0 whose constraint acts (KL_good within tol above chi at omega = 0)
        found[rows] = torch.where(moved, ok_f, found[rows])
        capped[rows] = torch.where(moved, ok_c, capped[rows])
        # or a certified point where the last step took off less than half of the residual (a
        # flat dual: capped multipliers, or omega and nu balancing each other), which more
        # sweeps would only refine within the tolerance
        tight = (pick(res).abs() * use).amax(-1) <= NEWTON_TIGHT * tol
        slow = ph_j > 0.25 * phi_before  # phi is a square: half the residual
        live[rows[(ok_f | ok_c) & (tight | slow) & moved]] = False
        if sweep > 0:  # no step improved: 10 times shorter steps from the same point, three times at most
            shrink[rows] = torch.where(moved, torch.ones_like(shrink[rows]), 0.1 * shrink[rows])
            live[rows[~moved & (shrink[rows] < 0.5e-3)]] = False  # then done if certified, else the zoom's
    done = found | capped
    out = dict(best, found=found, done=done)
    out["any"] = {k: best[k].clone() for k in ("log_eta", "omega", "nu", "kl_good", "kl_bad", "dual")}
    out["any"]["dual"] = torch.where(capped, best["dual"], torch.full_like(best["dual"], -math.inf))
    return out


def _bounds_view(prob: "_Problem", rows: torch.Tensor):
    """The bounds of the conditions `rows` as `_feasible` / `_kkt` read them (no sweep backend)."""
    pick = lambda t: None if t is None else t[rows]  # noqa: E731
    return SimpleNamespace(eps=prob.eps[rows], chi=pick(prob.chi), xi=pick(prob.xi), good=prob.good, bad=prob.bad)


def _step2(prob: "_Problem", log_eta0: torch.Tensor, opt, known: dict | None = None,
           start: tuple | None = None) -> dict:
    """Step 2 on m conditions: Newton (`_newton`) where opt["search"] is "newton", the zoom for the
    conditions it leaves uncertified; the zoom alone with "zoom". Returns `_zoom`'s dict."""
    if opt["search"] == "zoom":
        return _zoom(prob, log_eta0, opt, known)
    res = _newton(prob, log_eta0, opt, start)
    rest = torch.nonzero(~res["done"]).reshape(-1)
    if rest.numel():
        z = _zoom(prob.select(rest), log_eta0[rest], opt,
                  None if known is None else {k: v[rest] for k, v in known.items()})
        for k in ("log_eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad", "dual", "found"):
            res[k][rest] = z[k]
        for k in res["any"]:
            res["any"][k][rest] = z["any"][k]
    return res


def _kkt(best, prob: _Problem, cap_w: float, cap_n: float, tol: float) -> torch.Tensor:
    """Complementary slackness to tolerance for omega and nu ([m] bool) at a feasible pair: each
    multiplier is 0 or its constraint is active within tol (at the cap too: a capped multiplier
    whose constraint is slack is not optimal, a smaller one has a larger dual value)."""
    ok = torch.ones_like(best["omega"], dtype=torch.bool)
    if prob.good is not None:
        w, chi = best["omega"], prob.chi
        ok &= (w <= 0) | ((best["kl_good"] - chi).abs() <= tol * chi)
    if prob.bad is not None:
        n, xi = best["nu"], prob.xi
        ok &= (n <= 0) | ((best["kl_bad"] - xi).abs() <= tol * xi)
    return ok


def _box_kkt(pt, prob: _Problem, cap_w: float, cap_n: float, tol: float) -> torch.Tensor:
    """KKT conditions of the dual maximized over the box [0, cap_w] x [0, cap_n] ([m] bool).

    The dual is concave with d/d omega = KL_good - chi and d/d nu = xi - KL_bad, so a pair is the
    box maximizer when each multiplier sits at a bound its gradient pushes against, or inside with
    its gradient zero (to tol). Used by the "cap" fallback: once this holds no later zoom round can
    find a larger dual value, so the search may stop.
    """
    ok = torch.ones_like(pt["omega"], dtype=torch.bool)
    if prob.good is not None:
        w, g = pt["omega"], pt["kl_good"] - prob.chi
        band = tol * prob.chi
        ok &= ((w <= 0) & (g <= band)) | ((w >= cap_w) & (g >= -band)) | (g.abs() <= band)
    if prob.bad is not None:
        n, g = pt["nu"], prob.xi - pt["kl_bad"]
        band = tol * prob.xi
        ok &= ((n <= 0) & (g <= band)) | ((n >= cap_n) & (g >= -band)) | (g.abs() <= band)
    return ok & torch.isfinite(pt["dual"])


def evaluate_multipliers(dynamics, cost, prior, good=None, bad=None, eta=None, omega=None,
                         nu=None, backend: str = "auto", multiplier_order: str = "paper",
                         cost_good=None, cost_bad=None):
    """Lagrangian minimizers for multipliers [M, C] (one sweep): (stats dict of [M, C], BatchedPolicy).

    Stats: kl_prior, kl_good, kl_bad, cost (expected cost), dual (dual function value, with
    eps = chi = xi = 0, i.e. the Lagrangian without the constant terms), ok.
    multiplier_order, cost_good, cost_bad: as in `dualist_update`.
    """
    M = dynamics.M
    _check_order(multiplier_order, good, bad, cost_good, cost_bad)
    z = torch.zeros(M, dtype=dynamics.F.dtype, device=dynamics.F.device)
    prob = _Problem(dynamics, cost, prior, good, bad, z, z if good is not None else None,
                    z if bad is not None else None, resolve_backend(backend, dynamics.F),
                    multiplier_order, cost_good, cost_bad)
    zero = torch.zeros_like(eta)
    return prob.evaluate(eta, zero if omega is None else omega, zero if nu is None else nu)


def dualist_update(dynamics: LinearGaussianDynamics, cost: QuadraticCost,
                   prior: LinearGaussianPolicy, good: LinearGaussianPolicy | None = None,
                   bad: LinearGaussianPolicy | None = None, eps=None, chi=None, xi=None, *,
                   max_omega: float = 0.1, max_nu: float = 2.0, min_eta: float = 1e-8,
                   max_eta: float = 1e16, kl_tol: float = KL_TOL, eta_init=None,
                   omega_init=None, nu_init=None,
                   n_eta: int = 8, n_eta_pair: int = 3, n_eta_warm: int = 4,
                   warm_eta_decades: float = 1.5, max_eta_sweeps: int = 12,
                   max_rounds: int = 8, grid: int = 3, pair_eta_decades: float = 1.0,
                   max_candidates: int = 4096, infeasible: str = "relax",
                   backend: str = "auto", condition_block: int | None = None,
                   multiplier_order: str = "paper", cost_good: LinearGaussianPolicy | None = None,
                   cost_bad: LinearGaussianPolicy | None = None, search: str = "newton",
                   plain_eta=None) -> DualistResult:
    """Dualist (D-MDGPS) local policy update; MDGPS without good/bad, B-MDGPS with bad only.

    dynamics/cost/prior/good/bad are M-batched; eps, chi, xi are totals over the horizon (a float
    or [M]); chi is required with good, xi with bad. eta_init ([M] or float): warm start from the
    previous iteration's eta. omega_init / nu_init ([M] or float): the previous iteration's
    omega and nu, tried first (step 0 of the module docstring); ignored without good and bad.
    See the module docstring for the algorithm and the fallbacks.
    Options: max_omega / max_nu caps (the authors' 0.1 / 2.0), min_eta / max_eta, kl_tol (relative
    tolerance of every constraint), n_eta (eta candidates per sweep in step 1), n_eta_pair (per
    (omega, nu) pair in step 2), n_eta_warm and warm_eta_decades (step 0's candidates per sweep
    and the half-width of its first bracket around eta_init, in decades), max_eta_sweeps,
    max_rounds, grid (points per axis of the
    (omega, nu) grid), pair_eta_decades (half-width of a pair's first eta bracket), max_candidates
    (memory bound: conditions are swept in chunks of at most this many candidates).
    infeasible: what an infeasible condition falls back to: "relax" (drop xi, then chi; module
    docstring step 3) or "cap" (the multipliers of largest dual value within the caps, i.e. the
    penalty solution the authors' projected dual ascent converges to when the bounds cannot be
    met; fallback "capped"). Both are deterministic and set feasible=False.
    backend: "warp" (the fused sweep kernel of fused.py, float64 on cpu/cuda), "torch" (the
    batched torch sweep, any dtype) or "auto" (warp where available). Both give the same
    results to rounding.
    condition_block: solve at most this many conditions at a time (None: 128 on the CPU, all at
    once on a GPU). The stacked quadratic terms are [M, T, 4, dZ + 1, dZ + 1] (about 1 MB per
    condition and term at T = 500), so at M = 1024 one piece would hold several GiB; the results
    are the same either way, since conditions do not interact.
    search: step 2's search over (omega, nu), "newton" (the default) or "zoom" (module docstring).
    plain_eta ([M]): the eta of step 1's solution, where the caller has solved this problem without
    good and bad already (the relative bounds' plain step): step 1 is then one candidate per
    condition, checked (step 1 runs as usual unless every condition meets eps at it).
    multiplier_order: "paper" (the augmented cost of docs/design.md 3.4) or "authors" (their
    code's swap, `dgps.lqg.sweep.multiplier_roles`: nu weighs -log g, omega -log b, D = eta + nu
    - omega), the dual updates unchanged (omega from KL_good - chi, nu from xi - KL_bad). The
    swapped cost is no Lagrangian of the problem, so the KLs need not be monotone in omega and
    nu: the search still returns, with `feasible` / `status` measured on the exact KLs of the
    multipliers it chose. cost_good / cost_bad ("authors" only): the g (b) that nu (omega)
    weighs without a good (bad) constraint, required when bad (good) is given without good (bad).
    """
    _check_order(multiplier_order, good, bad, cost_good, cost_bad)
    check_pair(prior, dynamics)
    for n, q in (("good", good), ("bad", bad), ("cost_good", cost_good), ("cost_bad", cost_bad)):
        if q is not None:
            try:
                check_pair(q, dynamics)
            except ValueError as e:
                raise ValueError(f"{n}: {e}") from None
    if (cost.M, cost.T, cost.dZ) != (dynamics.M, dynamics.T, dynamics.dZ):
        raise ValueError(f"cost: (M, T, dZ) must be {(dynamics.M, dynamics.T, dynamics.dZ)}, "
                         f"got {(cost.M, cost.T, cost.dZ)}")
    if eps is None:
        raise ValueError("eps: required (total KL bound to the prior over the horizon)")
    if (good is None) != (chi is None):
        raise ValueError("chi: must be given exactly when good is given")
    if (bad is None) != (xi is None):
        raise ValueError("xi: must be given exactly when bad is given")
    if search not in ("newton", "zoom"):
        raise ValueError(f"search: expected 'newton' or 'zoom', got {search!r}")
    if infeasible not in ("relax", "cap"):
        raise ValueError(f"infeasible: expected 'relax' or 'cap', got {infeasible!r}")
    if not (max_omega >= 0 and max_nu >= 0 and 0 < min_eta < max_eta):
        raise ValueError("max_omega, max_nu: must be >= 0; min_eta/max_eta: 0 < min < max")
    if int(n_eta_warm) < 2 or not warm_eta_decades > 0:
        raise ValueError(f"n_eta_warm, warm_eta_decades: must be >= 2 and > 0, got {n_eta_warm}, "
                         f"{warm_eta_decades}")
    M = dynamics.M
    like = dynamics.F
    eps_t = _as_bound(eps, M, "eps", like)
    if bool((eps_t <= 0).any()):
        raise ValueError("eps: must be > 0")
    chi_t = None if chi is None else _as_bound(chi, M, "chi", like)
    xi_t = None if xi is None else _as_bound(xi, M, "xi", like)
    if condition_block is None:
        condition_block = M if like.device.type == "cuda" else 128
    if condition_block < 1:
        raise ValueError(f"condition_block: must be >= 1 (or None), got {condition_block}")
    opt = dict(max_omega=float(max_omega), max_nu=float(max_nu), min_eta=float(min_eta),
               max_eta=float(max_eta), kl_tol=float(kl_tol), n_eta=int(n_eta),
               n_eta_pair=int(n_eta_pair), n_eta_warm=int(n_eta_warm),
               warm_eta_decades=float(warm_eta_decades), max_eta_sweeps=int(max_eta_sweeps),
               max_rounds=int(max_rounds), grid=int(grid), pair_eta_decades=pair_eta_decades,
               max_candidates=int(max_candidates), infeasible=infeasible,
               multiplier_order=multiplier_order, search=search)
    backend = resolve_backend(backend, like)
    if M <= condition_block:
        return _solve_block(dynamics, cost, prior, good, bad, eps_t, chi_t, xi_t, eta_init, opt, backend,
                            omega_init, nu_init, cost_good, cost_bad, plain_eta)
    eta0, w0, n0, pe = (_per_condition(v, M, like) for v in (eta_init, omega_init, nu_init, plain_eta))
    part = lambda o, a, b: None if o is None else o[a:b]  # noqa: E731
    return _concat_results([
        _solve_block(dynamics[a:b], cost[a:b], prior[a:b], part(good, a, b), part(bad, a, b), eps_t[a:b],
                     part(chi_t, a, b), part(xi_t, a, b), part(eta0, a, b), opt, backend,
                     part(w0, a, b), part(n0, a, b), part(cost_good, a, b), part(cost_bad, a, b), part(pe, a, b))
        for a, b in ((a, min(M, a + condition_block)) for a in range(0, M, condition_block))])


def _check_order(order: str, good, bad, cost_good, cost_bad) -> None:
    """ValueError unless `order` is a multiplier order and the cost-only g / b fit it: given only
    with "authors", and there required where the other constraint's multiplier weighs them."""
    if order not in MULTIPLIER_ORDERS:
        raise ValueError(f"multiplier_order: expected one of {MULTIPLIER_ORDERS}, got {order!r}")
    if order == "paper" and (cost_good is not None or cost_bad is not None):
        raise ValueError("cost_good, cost_bad: only with multiplier_order='authors' (the paper's "
                         "cost weighs g and b by their own constraints' multipliers)")
    if order == "authors" and bad is not None and good is None and cost_good is None:
        raise ValueError("cost_good: required with multiplier_order='authors' and bad without good "
                         "(nu weighs -log g in the authors' augmented cost)")
    if order == "authors" and good is not None and bad is None and cost_bad is None:
        raise ValueError("cost_bad: required with multiplier_order='authors' and good without bad "
                         "(omega weighs -log b in the authors' augmented cost)")


def _per_condition(v, M: int, like: torch.Tensor) -> torch.Tensor | None:
    """A float or [M] tensor as an [M] tensor of like's dtype and device (None stays None)."""
    return None if v is None else torch.as_tensor(v, dtype=like.dtype, device=like.device).expand(M)


def _eta_bracket(eta_init, M: int, opt: dict, like: torch.Tensor, decades: float = 3.0):
    """First log-eta bracket [M, 1] x 2: the whole range, or +-decades around the warm start."""
    lmin, lmax = math.log(opt["min_eta"]), math.log(opt["max_eta"])
    if eta_init is None:
        return (torch.full((M, 1), lmin, dtype=like.dtype, device=like.device),
                torch.full((M, 1), lmax, dtype=like.dtype, device=like.device))
    e0 = _per_condition(eta_init, M, like).clamp(opt["min_eta"], opt["max_eta"])
    return ((e0.log() - decades * math.log(10.0)).clamp(min=lmin)[:, None],
            (e0.log() + decades * math.log(10.0)).clamp(max=lmax)[:, None])


def _solve_block(dynamics, cost, prior, good, bad, eps_t, chi_t, xi_t, eta_init, opt: dict,
                 backend: str, omega_init=None, nu_init=None, cost_good=None, cost_bad=None,
                 plain_eta=None) -> DualistResult:
    """Steps 0-4 of the module docstring for one block of conditions (arguments checked)."""
    M, like = dynamics.M, dynamics.F
    prob = _Problem(dynamics, cost, prior, good, bad, eps_t, chi_t, xi_t, backend,
                    opt["multiplier_order"], cost_good, cost_bad)
    dt, dev = like.dtype, like.device
    log_eta = torch.zeros(M, dtype=dt, device=dev)
    omega = torch.zeros(M, dtype=dt, device=dev)
    nu = torch.zeros(M, dtype=dt, device=dev)
    fallback, status = ["none"] * M, [""] * M
    rest = torch.arange(M, device=dev)
    warm = None
    has_warm = (good is not None or bad is not None) and (omega_init is not None or nu_init is not None)
    if has_warm and opt["search"] == "newton":
        # step 0 happens inside step 2: the warm pair (its eta shifted to keep D) is Newton's second
        # start, certified by the same checks
        w0, n0 = _warm_multipliers(omega_init, nu_init, M, like, opt, good is not None, bad is not None)
        e0 = torch.full_like(w0, math.nan) if eta_init is None else _per_condition(eta_init, M, like)
        warm = (e0.clamp_min(opt["min_eta"]).log(), w0, n0)
    elif has_warm:
        done, r0, w0, n0, capped = _warm_pair(prob, eta_init, omega_init, nu_init, opt)
        log_eta[done], omega[done], nu[done] = r0["log_eta"][done], w0[done], n0[done]
        for m in torch.nonzero(done).reshape(-1).tolist():
            status[m] = "infeasible" if bool(capped[m]) else (
                "dualist" if bool(w0[m] > 0) or bool(n0[m] > 0) else "eta_only")
            if bool(capped[m]):
                fallback[m] = "capped"
                log.info("dualist_update: condition %d infeasible (no multipliers within caps "
                         "satisfy all constraints); fallback capped (warm pair)", m)
        rest = torch.nonzero(~done).reshape(-1)
    if rest.numel():
        sub = prob if rest.numel() == M else prob.select(rest)
        e_rest = None if eta_init is None else _per_condition(eta_init, M, like)[rest]
        p_rest = None if plain_eta is None else _per_condition(plain_eta, M, like)[rest]
        w_rest = None if warm is None else tuple(t[rest] for t in warm)
        le, om, nv, fb, stt = _cold_search(sub, e_rest, opt, p_rest, w_rest)
        log_eta[rest], omega[rest], nu[rest] = le, om, nv
        for i, m in enumerate(rest.tolist()):
            fallback[m], status[m] = fb[i], stt[i]

    # step 4: final sweep at the chosen multipliers
    eta = log_eta.exp()
    ev, bp = prob.evaluate(eta[:, None], omega[:, None], nu[:, None])
    policy = bp.pick(torch.zeros(M, dtype=torch.long, device=dev))
    feasible = torch.tensor([f == "none" for f in fallback], device=dev) & ev["ok"][:, 0]
    return DualistResult(policy=policy, eta=eta, omega=omega, nu=nu,
                         kl_prior=ev["kl_prior"][:, 0], kl_good=ev["kl_good"][:, 0],
                         kl_bad=ev["kl_bad"][:, 0], expected_cost=ev["cost"][:, 0],
                         feasible=feasible, n_passes=prob.counter[0],
                         n_candidates=prob.candidates[0], fallback=fallback,
                         status=status, ok=ev["ok"][:, 0])


def _warm_multipliers(omega_init, nu_init, M: int, like: torch.Tensor, opt: dict, use_g: bool, use_b: bool):
    """The warm pair (omega, nu) [M] clipped to the box (0 where not given or not finite)."""
    w0, n0 = (torch.zeros_like(like) if v is None else torch.nan_to_num(_per_condition(v, M, like), nan=0.0)
              for v in (omega_init, nu_init))
    return (w0.clamp(0.0, opt["max_omega"] if use_g else 0.0),
            n0.clamp(0.0, opt["max_nu"] if use_b else 0.0))


def _warm_pair(prob: _Problem, eta_init, omega_init, nu_init, opt: dict):
    """Step 0: the eta-search at the warm pair (clipped to the box) and its certificate.

    Returns (done [M] bool, the search's dict of [M] tensors, omega [M], nu [M], capped [M]).
    A condition is done when the pair is feasible and satisfies complementary slackness (a KKT
    point of the concave dual, so optimal), or, with infeasible="cap", when it is usable,
    infeasible and satisfies the box KKT conditions: the box maximizer of the dual, at which the
    zoom also stops once nothing feasible has been found.
    """
    M, like = prob.eps.shape[0], prob.eps
    use_g, use_b = prob.good is not None, prob.bad is not None
    cap_w = opt["max_omega"] if use_g else 0.0
    cap_n = opt["max_nu"] if use_b else 0.0
    w0, n0 = _warm_multipliers(omega_init, nu_init, M, like, opt, use_g, use_b)
    # the pair's eta moves little between iterations: a narrower first bracket, fewer candidates
    lo, hi = _eta_bracket(eta_init, M, opt, like, opt["warm_eta_decades"])
    r = _eta_search(prob, w0[:, None], n0[:, None], lo, hi, dict(opt, n_eta=opt["n_eta_warm"]))
    r = {n: v[:, 0] for n, v in r.items()}
    pt = dict(r, omega=w0, nu=n0)
    tol = opt["kl_tol"]
    feas = _feasible({n: v[:, None] for n, v in r.items()}, prob, tol)[:, 0]
    done = feas & _kkt(pt, prob, cap_w, cap_n, tol)
    capped = torch.zeros_like(done)
    if opt["infeasible"] == "cap":
        capped = ~feas & r["ok"] & _box_kkt(pt, prob, cap_w, cap_n, tol)
    return done | capped, r, w0, n0, capped


def _known_eta_only(prob: _Problem, plain_eta: torch.Tensor, opt: dict) -> dict | None:
    """Step 1 from a known eta-only solution plain_eta [m] (`dualist_update`'s plain_eta): one
    sweep of one candidate per condition, giving its KLs to g and b. None unless every condition
    meets eps there as step 1 would have (then step 1 runs as usual)."""
    m, tol = prob.eps.shape[0], opt["kl_tol"]
    x = plain_eta.clamp(opt["min_eta"], opt["max_eta"]).log()
    z = torch.zeros(m, 1, dtype=x.dtype, device=x.device)
    ev = _evaluate_pairs(prob, x[:, None, None], z, z, torch.ones_like(z, dtype=torch.bool), opt["max_candidates"])
    r = {n: v[:, 0, 0] for n, v in ev.items()}
    at_floor = (x <= math.log(opt["min_eta"]) + 1e-9) & (r["kl_prior"] <= prob.eps)
    conv = r["ok"] & (((r["kl_prior"] - prob.eps).abs() <= tol * prob.eps) | at_floor)
    if not bool(conv.all()):
        return None
    return dict(r, log_eta=x, converged=conv, out_of_reach=torch.zeros_like(conv))


def _cold_search(prob: _Problem, eta_init, opt: dict, plain_eta: torch.Tensor | None = None,
                 warm: tuple | None = None):
    """Steps 1-3 of the module docstring: (log_eta, omega, nu [m] tensors, fallback, status)."""
    M, like = prob.eps.shape[0], prob.eps
    kl_tol, infeasible = opt["kl_tol"], opt["infeasible"]
    good, bad = prob.good, prob.bad
    dt, dev = like.dtype, like.device

    # step 1: eta only (one candidate per condition where the caller solved it already)
    z = torch.zeros(M, 1, dtype=dt, device=dev)
    r1 = None if plain_eta is None else _known_eta_only(prob, plain_eta, opt)
    if r1 is None:
        lo, hi = _eta_bracket(eta_init, M, opt, like)
        r1 = _eta_search(prob, z, z, lo, hi, opt)
        r1 = {n: v[:, 0] for n, v in r1.items()}
    log_eta = r1["log_eta"].clone()
    omega = torch.zeros(M, dtype=dt, device=dev)
    nu = torch.zeros(M, dtype=dt, device=dev)
    fallback = ["none"] * M
    status = ["eta_only" if r1["converged"][m] else "eta_unconverged" for m in range(M)]
    feas1 = _feasible({n: v[:, None] for n, v in r1.items()}, prob, kl_tol)[:, 0]

    # step 2: omega/nu zoom where the eta-only solution violates good/bad; not where eps is out
    # of reach even at max_eta (there omega and nu change D = eta + omega - nu by less than
    # rounding, so no pair of the box can meet it either)
    if good is not None or bad is not None:
        unreach = ~feas1 & r1["out_of_reach"]
        need = torch.nonzero(~feas1 & ~unreach).reshape(-1)
        for m in torch.nonzero(unreach).reshape(-1).tolist():
            fallback[m] = "capped" if infeasible == "cap" else ("drop_bad" if good is None else "drop_good_bad")
            status[m] = "infeasible"
            log.warning("dualist_update: condition %d infeasible (KL to the prior above eps even "
                        "at max_eta); fallback %s", m, fallback[m])
        if need.numel():
            sub = prob.select(need)
            res = _step2(sub, r1["log_eta"][need], opt, {k: r1[k][need] for k in _PAIR_KEYS},
                         None if warm is None else tuple(t[need] for t in warm))
            fnd = res["found"]
            idx_ok = need[fnd]
            log_eta[idx_ok] = res["log_eta"][fnd]
            omega[idx_ok] = res["omega"][fnd]
            nu[idx_ok] = res["nu"][fnd]
            for m in idx_ok.tolist():
                status[m] = "dualist"
            # step 3: fallbacks, deterministic
            bad_idx = need[~fnd]
            if bad_idx.numel() and infeasible == "cap":
                anyb = res["any"]
                for i in torch.nonzero(~fnd).reshape(-1).tolist():
                    m = int(need[i])
                    fallback[m] = "capped"
                    if bool(torch.isfinite(anyb["dual"][i])):
                        log_eta[m], omega[m], nu[m] = anyb["log_eta"][i], anyb["omega"][i], anyb["nu"][i]
            elif bad_idx.numel():
                if bad is not None and good is not None:
                    sub_g = prob.select(bad_idx, drop_bad=True)
                    g_ok = _feasible({n: v[bad_idx, None] for n, v in r1.items()}, sub_g,
                                     kl_tol)[:, 0]
                    zi = bad_idx[~g_ok]
                    res2 = None
                    if zi.numel():
                        res2 = _step2(prob.select(zi, drop_bad=True), r1["log_eta"][zi], opt)
                    for m in bad_idx[g_ok].tolist():
                        fallback[m] = "drop_bad"
                    if res2 is not None:
                        for i, m in enumerate(zi.tolist()):
                            if bool(res2["found"][i]):
                                fallback[m] = "drop_bad"
                                log_eta[m] = res2["log_eta"][i]
                                omega[m] = res2["omega"][i]
                            else:
                                fallback[m] = "drop_good_bad"
                else:
                    for m in bad_idx.tolist():
                        fallback[m] = "drop_bad" if good is None else "drop_good_bad"
            for m in bad_idx.tolist():
                status[m] = "infeasible"
                # "capped" is the expected regime of the authors' bounds (chi unreachable with
                # omega <= 0.1): logged at INFO; relaxing constraints is logged as a warning
                log.log(logging.INFO if fallback[m] == "capped" else logging.WARNING,
                        "dualist_update: condition %d infeasible (no multipliers within caps "
                        "satisfy all constraints); fallback %s", m, fallback[m])
    return log_eta, omega, nu, fallback, status
