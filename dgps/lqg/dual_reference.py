"""The paper's dual scheme, as the authors ran it: the readable reference of `dualist_update`.

Per condition, one LQG pass at a time (backward pass + forward pass + KLs for C = 1 candidate,
`evaluate_multipliers`): bisection of log eta over [1e-8, 1e16] with omega = nu = 0 until
|KL_prior - eps| < TOL eps (the MDGPS step), then projected Adam ascent on (log eta, omega, nu)
with the dual gradient (eta (KL_prior - eps), KL_good - chi, xi - KL_bad), omega clipped to
[0, max_omega], nu to [0, max_nu], until all three constraints hold to TOL (relative), at most
`max_passes` passes. A pass whose Q_uu is not positive definite doubles eta.

`dgps.lqg.dual.dualist_update` replaced it (batched candidates, regula falsi in eta, a zooming
grid over (omega, nu) and KKT certificates; its module docstring). Both solve the same concave
dual, so where the bounds are feasible they end at multipliers and KLs that agree within the
tolerance (tests/test_lqg_dual_reference.py); bench/lqg.py times the two.

`authors_update` is the scheme the authors' code runs (docs/authors_scenario.md 2.5;
DualistTrajOpt.update, _gradient_descent_all and _adam_all of robolearn/utils/traj_opt/
dualist_traj_opt.py at 29f206b), as a solver of the loop (`algo.dual_solver=reference`): eta
bracketing at the last (omega, nu), then projected Adam on the multipliers themselves, all
conditions stepping together but each on its own. It needs no monotonicity of the KLs in the
multipliers, so it also runs the authors' swapped augmented cost (multiplier_order "authors").
"""
from __future__ import annotations

import math

import torch

from dgps.lqg.backends import resolve_backend
from dgps.lqg.dual import DualistResult, _as_bound, _check_order, _Problem, evaluate_multipliers

__all__ = ["TOL", "reference_update", "authors_update"]

TOL = 0.1  # relative tolerance of every constraint (dualist_update's kl_tol default)


def _pass(prob, m, eta, omega, nu, backend="torch"):
    """One LQG pass for condition m (C = 1): its stats as floats."""
    one = lambda v: torch.tensor([[v]], dtype=torch.float64, device=prob[0].device)  # noqa
    st, _ = evaluate_multipliers(*(None if o is None else o.select(m) for o in prob), one(eta), one(omega), one(nu),
                                 backend=backend)
    return {n: float(v[0, 0]) for n, v in st.items()}


def _satisfied(st, eps, chi, xi, tol=TOL):
    return (abs(st["kl_prior"] - eps) <= tol * eps and st["kl_good"] <= chi * (1 + tol)
            and st["kl_bad"] >= xi * (1 - tol))


def reference_update(prob, eps, chi, xi, max_omega=0.1, max_nu=2.0, max_passes=500,
                     lr=(0.1, 0.005, 0.05), backend="torch", tol=TOL):
    """The original scheme, one condition and one LQG pass at a time (module docstring).

    prob: (dynamics, cost, prior, good, bad), M-batched; eps, chi, xi [M] totals over the
    horizon. Returns lists over the conditions: eta, omega, nu, kl_prior, kl_good, kl_bad and
    passes (LQG passes used). backend: the sweep of each pass ("torch" the reference, "warp");
    tol: the relative tolerance of the constraints. Without good / bad (prob[3], prob[4] None,
    chi / xi ignored) it is the MDGPS step: the bisection alone."""
    M = prob[0].M
    max_omega = max_omega if prob[3] is not None else 0.0  # a missing reference's multiplier stays 0
    max_nu = max_nu if prob[4] is not None else 0.0
    out = {n: [] for n in ("eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad", "passes")}
    for m in range(M):
        e = float(eps[m])
        c = float(chi[m]) if prob[3] is not None else math.inf  # no constraint: always met
        x = float(xi[m]) if prob[4] is not None else -math.inf
        lo, hi = math.log(1e-8), math.log(1e16)
        passes = 0
        st = None
        while passes < max_passes:
            mid = 0.5 * (lo + hi)
            st = _pass(prob, m, math.exp(mid), 0.0, 0.0, backend)
            passes += 1
            if not st["ok"] or st["kl_prior"] > e:
                lo = mid
            else:
                hi = mid
            if st["ok"] and abs(st["kl_prior"] - e) < tol * e:
                break
        theta = [mid, 0.0, 0.0]  # log eta, omega, nu
        mom, vel = [0.0] * 3, [0.0] * 3
        b1, b2, k = 0.9, 0.999, 0
        while passes < max_passes and not (st["ok"] and _satisfied(st, e, c, x, tol)):
            if not st["ok"]:
                theta[0] += math.log(2.0)  # Q_uu not PD: eta too small
            else:
                eta = math.exp(theta[0])
                grad = [eta * (st["kl_prior"] - e), st["kl_good"] - c if prob[3] is not None else 0.0,
                        x - st["kl_bad"] if prob[4] is not None else 0.0]
                k += 1
                for i in range(3):
                    mom[i] = b1 * mom[i] + (1 - b1) * grad[i]
                    vel[i] = b2 * vel[i] + (1 - b2) * grad[i] ** 2
                    step = lr[i] * (mom[i] / (1 - b1**k)) / (math.sqrt(vel[i] / (1 - b2**k)) + 1e-8)
                    theta[i] += step  # ascent on the dual
            theta[0] = min(max(theta[0], math.log(1e-8)), math.log(1e16))
            theta[1] = min(max(theta[1], 0.0), max_omega)
            theta[2] = min(max(theta[2], 0.0), max_nu)
            st = _pass(prob, m, math.exp(theta[0]), theta[1], theta[2], backend)
            passes += 1
        for n, v in (("eta", math.exp(theta[0])), ("omega", theta[1]), ("nu", theta[2]),
                     ("kl_prior", st["kl_prior"]), ("kl_good", st["kl_good"]),
                     ("kl_bad", st["kl_bad"]), ("passes", passes)):
            out[n].append(v)
    return out


# ---------------------------------------------------------------------------------------------
# the authors' scheme (module docstring), all conditions at once, each with its own state [M]
# ---------------------------------------------------------------------------------------------
ADAM_BETAS, ADAM_EPS = (0.9, 0.999), 1e-8  # the authors' BETA1, BETA2, EPS
MAX_PD_RETRIES = 64  # eta0 + 1e-4 * 2^64 is far beyond max_eta: the retries end there


def _backward(prob, rows, eta, omega, nu, del0: float, max_eta: float):
    """One of the authors' backward passes for conditions rows [R] at multipliers [R]: where Q_uu
    is not positive definite (or D <= 0), eta = eta0 + del with del = del0, doubling per failure
    (their dual_to_check 'eta'). Returns (stats dict of [R] tensors, the eta that was used [R])."""
    eta0, eta = eta.clone(), eta.clone()
    step = torch.full_like(eta, del0)
    out = {}
    todo = torch.arange(rows.numel(), device=rows.device)
    for _ in range(MAX_PD_RETRIES):
        ev, _ = prob.evaluate(eta[todo, None], omega[todo, None], nu[todo, None], want_policy=False,
                              rows=rows[todo])
        for n, v in ev.items():
            out.setdefault(n, torch.zeros(rows.numel(), dtype=v.dtype, device=v.device))[todo] = v[:, 0]
        failed = todo[~ev["ok"][:, 0]]
        if failed.numel() == 0:
            break
        eta[failed] = (eta0[failed] + step[failed]).clamp(max=max_eta)
        step[failed] *= 2.0
        todo = failed
    return out, eta


def _violations(st, prob, rows):
    """The authors' constraint gradients [R, 3] in their order (eta, nu, omega): KL_prior - eps,
    xi - KL_bad, KL_good - chi (0 for an absent constraint)."""
    z = torch.zeros_like(st["kl_prior"])
    return torch.stack([st["kl_prior"] - prob.eps[rows],
                        z if prob.bad is None else prob.xi[rows] - st["kl_bad"],
                        z if prob.good is None else st["kl_good"] - prob.chi[rows]], -1)


def _converged(con, bounds, ok, tol: float):
    """[R, 3] bool: |violation| < tol * bound for each constraint (their _conv_*_check: two-sided for
    all three), True for an absent one (bound None)."""
    out = []
    for j, b in enumerate(bounds):
        out.append(torch.ones_like(ok) if b is None else ok & (con[:, j].abs() < tol * b))
    return torch.stack(out, -1)


def _live_pass(prob, duals, used, live, hi_d, del0):
    """One backward pass of the live conditions at their duals [M, 3] (eta, nu, omega): eta as
    the pass raised it (a non-PD Q_uu raises it) written back into `duals`, and those duals
    recorded in `used` (the ones the policy came from). None when no condition is live, else
    (rows [R], the pass's statistics, eta [R])."""
    rows = torch.nonzero(live).reshape(-1)
    if rows.numel() == 0:
        return None
    st, e = _backward(prob, rows, duals[rows, 0], duals[rows, 2], duals[rows, 1], del0, float(hi_d[0, 0]))
    duals[rows, 0] = e
    used[rows] = duals[rows]
    return rows, st, e


def _bracket(prob, duals, lo_d, hi_d, tol, passes, del0):
    """Step 1 of the authors' update (_gradient_descent_all with eta alone) on duals [M, 3] (eta,
    nu, omega) in place: eta * 10 / / 10 or the geometric mean of its bracket, until
    |KL_prior - eps| < tol eps or eta changes by <= 5 %, at most `passes` passes. Returns
    eta_conv [M] and the duals each condition's last pass used [M, 3]."""
    M = duals.shape[0]
    lo, hi = lo_d[:, 0].clone(), hi_d[:, 0].clone()
    live = torch.ones(M, dtype=torch.bool, device=duals.device)
    conv = torch.zeros_like(live)
    prev = duals[:, 0].clone()
    used = duals.clone()
    for itr in range(passes):
        step_out = _live_pass(prob, duals, used, live, hi_d, del0)
        if step_out is None:
            break
        rows, st, e = step_out
        con = st["kl_prior"] - prob.eps[rows]
        cv = st["ok"] & (con.abs() < tol * prob.eps[rows])
        conv[rows] = cv
        stop = cv | ((prev[rows] - e).abs() / e <= 0.05) if itr > 0 else torch.zeros_like(cv)
        live[rows[stop]] = False
        go, big = rows[~stop & ~cv], (con < 0)[~stop & ~cv]  # con < 0: eta too big
        hi[go] = torch.where(big, duals[go, 0], hi[go])
        lo[go] = torch.where(big, lo[go], duals[go, 0])
        geom = (lo[go] * hi[go]).sqrt()
        prev[rows] = e
        duals[go, 0] = torch.where(big, torch.maximum(geom, 0.1 * hi[go]), torch.minimum(geom, 10.0 * lo[go]))
    return conv, used


def _adam(prob, duals, lo_d, hi_d, opt_mask, tol, alpha, passes, del0):
    """Step 2 (_adam_all): projected Adam ascent on the duals [M, 3] (eta, nu, omega) in place with
    gradient _violations (zero where opt_mask [3] is False), clipped to [lo_d, hi_d] [M, 3];
    a condition stops when each constraint is converged or (the authors' test, after the step)
    its dual sits at a bound. Returns (convs [M, 3], the duals of each condition's last backward
    pass [M, 3]: its policy's; the returned duals are one step further, as the authors')."""
    M = duals.shape[0]
    (b1, b2), bounds = ADAM_BETAS, (prob.eps, prob.xi, prob.chi)
    mom, vel = torch.zeros_like(duals), torch.zeros_like(duals)
    live = torch.ones(M, dtype=torch.bool, device=duals.device)
    convs = torch.zeros(M, 3, dtype=torch.bool, device=duals.device)
    used = duals.clone()
    for itr in range(passes):
        step_out = _live_pass(prob, duals, used, live, hi_d, del0)
        if step_out is None:
            break
        rows, st, e = step_out
        con = _violations(st, prob, rows) * opt_mask
        cv = _converged(con, [None if b is None else b[rows] for b in bounds], st["ok"], tol)
        mom[rows] = b1 * mom[rows] + (1 - b1) * con
        vel[rows] = b2 * vel[rows] + (1 - b2) * con * con
        step = alpha * (mom[rows] / (1 - b1 ** (itr + 1))) / ((vel[rows] / (1 - b2 ** (itr + 1))).sqrt() + ADAM_EPS)
        new = torch.minimum(torch.maximum(duals[rows] + step, lo_d[rows]), hi_d[rows])
        duals[rows] = new
        # their `not conv and dual <= min or dual >= max`: a dual at a bound counts as converged
        cv = cv | (new <= lo_d[rows]) | (new >= hi_d[rows])
        convs[rows] = cv
        live[rows[cv.all(-1)]] = False
    return convs, used


def authors_update(dynamics, cost, prior, good=None, bad=None, eps=None, chi=None, xi=None, *,
                   max_omega: float = 0.1, max_nu: float = 2.0, min_eta: float = 1e-8,
                   max_eta: float = 1e16, min_dual: float = 1e-8, kl_tol: float = TOL,
                   eta_init=None, omega_init=None, nu_init=None, multiplier_order: str = "paper",
                   cost_good=None, cost_bad=None, alpha: float = 0.5, adam_passes: int = 500,
                   bracket_passes: int = 50, del0: float = 1e-4, backend: str = "auto",
                   infeasible: str = "cap") -> DualistResult:
    """The authors' dual scheme (module docstring) with the interface of `dualist_update`.

    dynamics/cost/prior/good/bad [M], eps/chi/xi totals (float or [M]), multiplier_order /
    cost_good / cost_bad as there. Multipliers: eta in [min_eta, max_eta], nu in [min_dual,
    max_nu] with bad (else 0), omega in [min_dual, max_omega] with good (else 0); the warm start
    is the previous iteration's eta (1 if None), omega, nu (min_dual if None), as the authors'
    algorithm.cur[m]. Without good and bad only the eta bracketing runs (their MDGPS). With them:
    the bracketing at the warm (omega, nu), projected Adam (alpha, `adam_passes` passes), and a
    second Adam run where eta is still unconverged. The policy is the last backward pass's, as
    theirs; the result reports the multipliers of that pass (theirs keep one Adam step more) and
    its exact KLs, and the duals where it ended as `next_multipliers` (the next iteration's warm
    start, as theirs); `feasible` is the solver's test (KL_prior <= eps (1 + tol), KL_good <= chi
    (1 + tol), KL_bad >= xi (1 - tol)), an infeasible condition has fallback "capped" (the
    penalty solution the ascent ends at) and status "infeasible"; `infeasible` must be "cap"
    (there is nothing to relax: the scheme never drops a constraint).
    """
    if infeasible != "cap":
        raise ValueError(f"infeasible: the authors' scheme ends at the penalty solution ('cap'), got {infeasible!r}")
    _check_order(multiplier_order, good, bad, cost_good, cost_bad)
    if (good is None) != (chi is None) or (bad is None) != (xi is None) or eps is None:
        raise ValueError("eps: required; chi / xi: exactly when good / bad is given")
    M, like = dynamics.M, dynamics.F
    eps_t = _as_bound(eps, M, "eps", like)
    chi_t = None if chi is None else _as_bound(chi, M, "chi", like)
    xi_t = None if xi is None else _as_bound(xi, M, "xi", like)
    prob = _Problem(dynamics, cost, prior, good, bad, eps_t, chi_t, xi_t, resolve_backend(backend, like),
                    multiplier_order, cost_good, cost_bad)
    use = (True, bad is not None, good is not None)  # (eta, nu, omega)
    lo = torch.tensor([min_eta, min_dual if use[1] else 0.0, min_dual if use[2] else 0.0], dtype=like.dtype,
                      device=like.device).expand(M, 3).contiguous()
    hi = torch.tensor([max_eta, max_nu if use[1] else 0.0, max_omega if use[2] else 0.0], dtype=like.dtype,
                      device=like.device).expand(M, 3).contiguous()
    start = [eta_init if eta_init is not None else 1.0, nu_init if nu_init is not None else min_dual,
             omega_init if omega_init is not None else min_dual]
    duals = torch.stack([torch.as_tensor(v, dtype=like.dtype, device=like.device).expand(M).clone()
                         for v in start], -1)
    duals = torch.nan_to_num(duals, nan=min_dual)
    duals = torch.minimum(torch.maximum(duals, lo), hi)
    eta_conv, used = _bracket(prob, duals, lo, hi, kl_tol, bracket_passes, del0)
    if use[1] or use[2]:
        mask = torch.tensor([1.0, float(use[1]), float(use[2])], dtype=like.dtype, device=like.device)
        convs, used = _adam(prob, duals, lo, hi, mask, kl_tol, alpha, adam_passes, del0)
        again = torch.nonzero(~convs[:, 0]).reshape(-1)
        if again.numel():  # their second Adam run, from where the first ended
            sub = duals[again].clone()
            c2, u2 = _adam(prob.select(again), sub, lo[again], hi[again], mask, kl_tol, alpha, adam_passes, del0)
            convs[again], used[again], duals[again] = c2, u2, sub
        eta_conv = convs[:, 0]
    return _final(prob, used, duals, eta_conv, kl_tol, min_dual)


def _final(prob, used, duals, eta_conv, tol: float, min_dual: float) -> DualistResult:
    """The policy and exact KLs at each condition's last multipliers used [M, 3] (eta, nu, omega),
    with the flags of `authors_update`; duals [M, 3]: where the scheme ended, the next warm start."""
    M = used.shape[0]
    eta, nu, omega = used[:, 0], used[:, 1], used[:, 2]
    ev, bp = prob.evaluate(eta[:, None], omega[:, None], nu[:, None])
    ev = {n: v[:, 0] for n, v in ev.items()}
    feas = ev["ok"] & (ev["kl_prior"] <= prob.eps * (1 + tol))
    if prob.good is not None:
        feas &= ev["kl_good"] <= prob.chi * (1 + tol)
    if prob.bad is not None:
        feas &= ev["kl_bad"] >= prob.xi * (1 - tol)
    # "dualist": a multiplier above its floor min_dual (the authors' duals never reach 0)
    moved = ((omega > min_dual) & (prob.good is not None)) | ((nu > min_dual) & (prob.bad is not None))
    status = ["infeasible" if not bool(feas[m]) else "eta_unconverged" if not bool(eta_conv[m]) else
              "dualist" if bool(moved[m]) else "eta_only" for m in range(M)]
    return DualistResult(policy=bp.pick(torch.zeros(M, dtype=torch.long, device=used.device)),
                         eta=eta.clone(), omega=omega.clone(), nu=nu.clone(), kl_prior=ev["kl_prior"],
                         kl_good=ev["kl_good"], kl_bad=ev["kl_bad"], expected_cost=ev["cost"], feasible=feas,
                         n_passes=prob.counter[0], n_candidates=prob.candidates[0],
                         fallback=["none" if bool(f) else "capped" for f in feas], status=status, ok=ev["ok"],
                         next_multipliers=(duals[:, 0].clone(), duals[:, 2].clone(), duals[:, 1].clone()))
