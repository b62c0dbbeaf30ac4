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
"""
from __future__ import annotations

import math

import torch

from dgps.lqg.dual import evaluate_multipliers

__all__ = ["TOL", "reference_update"]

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
