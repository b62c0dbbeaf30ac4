"""Property-based tests (hypothesis) of the LQG solver on random valid problems.

Inputs: `tests.lqg_problems.random_problem` (stable dynamics, convex cost, SPD covariances) with random
sizes, seeds, distances of the good/bad distributions and cost scales. Properties: every output is
finite, covariances are positive definite (Cholesky succeeds), KL >= 0 (and KL(p||p) = 0), and the
multipliers respect their caps; D = eta + omega - nu <= 0 is reported infeasible, never a NaN.
"""
import math

import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dgps.lqg import dualist_update, evaluate_multipliers, forward_pass, kl_divergence
from tests.lqg_problems import random_problem

SETTINGS = dict(max_examples=30, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow])


@st.composite
def problems(draw):
    M = draw(st.integers(1, 3))
    T = draw(st.integers(2, 6))
    dX = draw(st.integers(1, 4))
    dU = draw(st.integers(1, 3))
    seed = draw(st.integers(0, 2**31 - 1))
    good = draw(st.floats(0.0, 2.0))
    bad = draw(st.floats(0.0, 3.0))
    scale = 10.0 ** draw(st.floats(-2.0, 2.0))
    ref_var = 10.0 ** draw(st.floats(-1.5, 0.5))
    return random_problem(M, T, dX, dU, seed=seed, good_shift=good, bad_shift=bad, cost_scale=scale,
                          ref_var=ref_var)


def is_pd(a: torch.Tensor) -> bool:
    return bool((torch.linalg.cholesky_ex(0.5 * (a + a.mT))[1] == 0).all())


def kl_tol(*kls: torch.Tensor) -> float:
    return 1e-9 * (1.0 + max(float(k.abs().max()) for k in kls))


@settings(**SETTINGS)
@given(problems())
def test_forward_pass_finite_and_pd(prob):
    dyn, _, prior, good, _ = prob
    for pol in (prior, good):
        mu, sigma = forward_pass(pol, dyn)
        assert torch.isfinite(mu).all() and torch.isfinite(sigma).all()
        assert torch.allclose(sigma, sigma.mT)
        assert is_pd(sigma)


@settings(**SETTINGS)
@given(problems())
def test_kl_nonnegative_and_zero_on_itself(prob):
    dyn, _, prior, good, bad = prob
    kls = [kl_divergence(p, q, dyn) for p, q in ((prior, good), (good, prior), (prior, bad), (bad, good))]
    tol = kl_tol(*kls)
    for kl in kls:
        assert torch.isfinite(kl).all()
        assert (kl >= -tol).all(), kl
    assert kl_divergence(prior, prior, dyn).abs().max() < 1e-9


@settings(**SETTINGS)
@given(problems(), st.integers(1, 4), st.data())
def test_evaluate_multipliers_pd_or_flagged(prob, C, data):
    dyn, cost, prior, good, bad = prob
    M = dyn.M
    draw = lambda lo, hi: torch.tensor(  # noqa: E731
        data.draw(st.lists(st.floats(lo, hi), min_size=M * C, max_size=M * C)), dtype=torch.float64).view(M, C)
    eta = 10.0 ** draw(-3.0, 4.0)
    omega = draw(0.0, 0.1)
    nu = draw(0.0, 2.0)
    stats, bp = evaluate_multipliers(dyn, cost, prior, good, bad, eta=eta, omega=omega, nu=nu)
    ok = stats["ok"]
    assert not bool((ok & (eta + omega - nu <= 0)).any())  # D <= 0 is never a valid candidate
    for n in ("kl_prior", "kl_good", "kl_bad", "cost"):
        assert torch.isfinite(stats[n]).all(), n
    for n in ("kl_prior", "kl_good", "kl_bad"):
        assert (stats[n][ok] >= -kl_tol(stats[n])).all(), n
    if bool(ok.any()):
        cov = bp.cov[ok]
        assert torch.isfinite(cov).all() and torch.isfinite(bp.K[ok]).all() and torch.isfinite(bp.k[ok]).all()
        assert is_pd(cov)


@settings(**SETTINGS)
@given(problems(), st.floats(0.05, 5.0), st.floats(0.05, 5.0), st.floats(0.0, 20.0), st.booleans())
def test_dualist_update_outputs_valid(prob, eps, chi, xi, with_good_bad):
    dyn, cost, prior, good, bad = prob
    T = dyn.T
    kw = dict(good=good, bad=bad, chi=chi * T, xi=xi * T) if with_good_bad else {}
    res = dualist_update(dyn, cost, prior, eps=eps * T, max_omega=0.1, max_nu=2.0, **kw)
    pol = res.policy
    for name in ("K", "k", "cov"):
        assert torch.isfinite(getattr(pol, name)).all(), name
    assert is_pd(pol.cov)
    for name in ("eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad", "expected_cost"):
        assert torch.isfinite(getattr(res, name)).all(), name
    assert (res.eta > 0).all()
    assert ((res.omega >= 0) & (res.omega <= 0.1 + 1e-12)).all()
    assert ((res.nu >= 0) & (res.nu <= 2.0 + 1e-12)).all()
    assert (res.eta + res.omega - res.nu > 0).all()
    for kl in (res.kl_prior, res.kl_good, res.kl_bad):
        assert (kl >= -kl_tol(kl)).all()
    # the reported KL is the KL of the returned policy (recomputed independently)
    kl_p = kl_divergence(pol, prior, dyn)
    assert torch.allclose(kl_p, res.kl_prior, rtol=1e-6, atol=1e-8 * (1 + float(kl_p.abs().max())))
    assert res.n_passes >= 1 and not math.isnan(float(res.expected_cost.sum()))


@settings(**SETTINGS)
@given(problems())
def test_backward_pass_convex_cost_pd_and_last_step_closed_form(prob):
    """Convex cost: every Q_uu is PD (ok), outputs finite; at t = T-1 (V_T = 0) C = L_uu^{-1},
    K = -L_uu^{-1} L_ux, k = -L_uu^{-1} l_u exactly (independent closed form)."""
    from dgps.lqg import backward_pass

    dyn, cost, _, _, _ = prob
    pol, ok = backward_pass(dyn, cost)
    assert bool(ok.all())
    for n in ("K", "k", "cov"):
        assert torch.isfinite(getattr(pol, n)).all(), n
    assert is_pd(pol.cov)
    dX = dyn.dX
    Luu, Lux, lu = cost.L[:, -1, dX:, dX:], cost.L[:, -1, dX:, :dX], cost.l[:, -1, dX:]
    inv = torch.linalg.inv(Luu)
    torch.testing.assert_close(pol.cov[:, -1], inv, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(pol.K[:, -1], -inv @ Lux, rtol=1e-8, atol=1e-10)
    torch.testing.assert_close(pol.k[:, -1], -(inv @ lu.unsqueeze(-1)).squeeze(-1), rtol=1e-8, atol=1e-10)
