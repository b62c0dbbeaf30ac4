"""algo.multiplier_order=authors: the authors' swapped augmented cost (docs/authors_scenario.md 2.5),
[C + eta P(pbar) + nu P(g) - omega P(b)] / (eta + nu - omega), in the torch sweep and the fused
Warp sweep, the sign of what it does, and the solvers that run it (the batched search and the
authors' scheme, dgps/lqg/dual_reference.py authors_update)."""
import math

import pytest
import torch

from dgps.lqg import backward_pass, evaluate_multipliers, kl_divergence, policy_log_density_quadratic
from dgps.lqg.dual import FALLBACKS, dualist_update
from dgps.lqg.dual_reference import authors_update
from dgps.lqg.sweep import multiplier_roles, term_weights
from dgps.lqg.types import QuadraticCost
from tests.lqg_problems import random_problem

F64 = torch.float64
STATUSES = ("eta_only", "eta_unconverged", "dualist", "infeasible")


def _multipliers(seed=0, shape=(3, 7)):
    g = torch.Generator().manual_seed(seed)
    eta = torch.rand(*shape, generator=g, dtype=F64) * 2.0
    omega = torch.rand(*shape, generator=g, dtype=F64) * 1.5
    nu = torch.rand(*shape, generator=g, dtype=F64) * 1.5
    return eta, omega, nu


def test_swapped_weights_match_the_closed_form():
    """term_weights: [1, eta, nu, -omega] / (eta + nu - omega) for "authors", [1, eta, omega, -nu] /
    (eta + omega - nu) for "paper", the columns of absent references dropped, valid where D > 0."""
    eta, omega, nu = _multipliers()
    for order, (D, wg, wb) in (("authors", (eta + nu - omega, nu, -omega)),
                               ("paper", (eta + omega - nu, omega, -nu))):
        w, valid = term_weights(eta, omega, nu, True, True, order)
        assert torch.equal(valid, D > 0) and bool(valid.any()) and bool((~valid).any())
        Ds = torch.where(D > 0, D, torch.ones_like(D))
        expect = torch.stack([torch.ones_like(eta), eta, wg, wb], -1) / Ds[..., None]
        torch.testing.assert_close(w, expect, rtol=1e-15, atol=0)
        w_g, _ = term_weights(eta, omega, nu, True, False, order)  # no b term: only its column goes
        torch.testing.assert_close(w_g, expect[..., :3], rtol=1e-15, atol=0)
        w_b, _ = term_weights(eta, omega, nu, False, True, order)
        torch.testing.assert_close(w_b, expect[..., [0, 1, 3]], rtol=1e-15, atol=0)
    # one concrete value by hand: eta 1, omega 0.25, nu 0.5 -> D = 1.25
    w, _ = term_weights(*(torch.tensor([v], dtype=F64) for v in (1.0, 0.25, 0.5)), True, True, "authors")
    assert w[0].tolist() == pytest.approx([0.8, 0.8, 0.4, -0.2], abs=1e-15)
    with pytest.raises(ValueError, match="multiplier_order"):
        multiplier_roles(eta, omega, nu, "swapped")


def _augmented_by_hand(prob, eta, omega, nu, pull, push):
    """The authors' augmented cost of one multiplier set, assembled from the -log q quadratics."""
    dyn, cost, prior = prob[:3]
    D = eta + nu - omega
    L, l = cost.L.clone(), cost.l.clone()
    for q, w in ((prior, eta), (pull, nu), (push, -omega)):
        if q is None:
            continue
        Lq, lq = policy_log_density_quadratic(q)
        L, l = L + w * Lq, l + w * lq
    return QuadraticCost(L / D, l / D, cost.c / D)


@pytest.mark.parametrize("variant", ["dmdgps", "bmdgps", "gmdgps"])
def test_swapped_sweep_is_the_backward_pass_of_the_swapped_cost(variant):
    """Both sweeps at multipliers (eta, omega, nu) return the max-entropy LQG solution of the cost
    assembled by hand; B-MDGPS needs g in the cost (cost_good), G-MDGPS b (cost_bad)."""
    prob = random_problem(M=2, T=12, dX=3, dU=2, seed=5)
    dyn, cost, prior, good, bad = prob
    eta, omega, nu = 2.0, (0.3 if variant != "bmdgps" else 0.0), (0.7 if variant != "gmdgps" else 0.0)
    g_c, b_c = (good, bad) if variant == "dmdgps" else ((None, bad) if variant == "bmdgps" else (good, None))
    kw = {"cost_good": good} if variant == "bmdgps" else ({"cost_bad": bad} if variant == "gmdgps" else {})
    ref, ok = backward_pass(dyn, _augmented_by_hand(prob, eta, omega, nu, good, bad))
    assert bool(ok.all())
    full = lambda v: torch.full((2, 1), v, dtype=F64)  # noqa: E731
    for backend in ("torch", "warp"):
        st, bp = evaluate_multipliers(dyn, cost, prior, g_c, b_c, eta=full(eta), omega=full(omega), nu=full(nu),
                                      backend=backend, multiplier_order="authors", **kw)
        pol = bp.pick(torch.zeros(2, dtype=torch.long))
        assert bool(st["ok"].all())
        for a, b in ((pol.K, ref.K), (pol.k, ref.k), (pol.cov, ref.cov)):
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)
        # the reported KLs are those of the constraints the variant has, measured exactly
        if g_c is not None:
            torch.testing.assert_close(st["kl_good"][:, 0], kl_divergence(pol, good, dyn), rtol=1e-9, atol=0)
        else:
            assert bool((st["kl_good"] == 0).all())
        if b_c is not None:
            torch.testing.assert_close(st["kl_bad"][:, 0], kl_divergence(pol, bad, dyn), rtol=1e-9, atol=0)


def test_torch_and_fused_sweeps_agree_with_the_swap():
    """Candidates [M, C] with the swap on both sweeps, quantity by quantity (including candidates
    with D = eta + nu - omega <= 0, flagged on both), and the whole batched search."""
    dyn, cost, prior, good, bad = random_problem(M=3, T=20, dX=4, dU=2, seed=2)
    eta, omega, nu = _multipliers(1, (3, 6))
    eta = eta + 0.2
    omega[:, 0] = eta[:, 0] + nu[:, 0] + 0.5  # D < 0
    out = {}
    for backend in ("torch", "warp"):
        out[backend] = evaluate_multipliers(dyn, cost, prior, good, bad, eta=eta, omega=omega, nu=nu,
                                            backend=backend, multiplier_order="authors")
    (st_t, bp_t), (st_w, bp_w) = out["torch"], out["warp"]
    assert torch.equal(st_t["ok"], st_w["ok"]) and not bool(st_t["ok"][:, 0].any())
    for n in ("kl_prior", "kl_good", "kl_bad", "cost"):
        torch.testing.assert_close(st_t[n], st_w[n], rtol=1e-9, atol=1e-9)
    for n in ("K", "k", "cov"):
        torch.testing.assert_close(getattr(bp_t, n), getattr(bp_w, n), rtol=1e-9, atol=1e-10)
    res = {b: dualist_update(dyn, cost, prior, None, bad, eps=5.0, xi=300.0, backend=b, infeasible="cap",
                             multiplier_order="authors", cost_good=good) for b in ("torch", "warp")}
    for n in ("eta", "omega", "nu", "kl_prior", "kl_bad", "expected_cost"):
        torch.testing.assert_close(getattr(res["torch"], n), getattr(res["warp"], n), rtol=1e-7, atol=1e-9)
    assert res["torch"].status == res["warp"].status and res["torch"].fallback == res["warp"].fallback


def test_with_the_swap_nu_pulls_towards_g_and_omega_pushes_from_b():
    """The sign of the swap: in the authors' B-MDGPS the bad constraint's multiplier nu weighs
    -log g, so KL(p || g) falls as nu grows (the paper's nu pushes from b: KL(p || b) rises); in
    their D-MDGPS omega weighs -log b with a minus, so KL(p || b) rises with omega."""
    dyn, cost, prior, good, bad = random_problem(M=3, T=30, dX=4, dU=2, seed=7, ref_var=0.5)
    C = 6
    grid = torch.linspace(0.0, 3.0, C, dtype=F64).expand(3, C).contiguous()
    eta = torch.full((3, C), 1.0, dtype=F64)

    def kls(q, **kw):
        st, bp = evaluate_multipliers(dyn, cost, prior, eta=eta, **kw)
        assert bool(st["ok"].all())  # Q_uu PD at every candidate: a real solution each
        return torch.stack([kl_divergence(bp.pick(torch.full((3,), c, dtype=torch.long)), q, dyn) for c in range(C)], 1)

    kl_g = kls(good, bad=bad, nu=grid, multiplier_order="authors", cost_good=good)
    assert bool((kl_g.diff(dim=1) < 0).all()), kl_g
    kl_b_paper = kls(bad, bad=bad, nu=0.1 * grid)  # paper: nu pushes from b (Q_uu PD up to nu = 0.3)
    assert bool((kl_b_paper.diff(dim=1) > 0).all()), kl_b_paper
    om = 0.1 * grid  # authors: -omega P(b) (Q_uu PD up to omega = 0.3)
    kl_b = kls(bad, good=good, bad=bad, omega=om, multiplier_order="authors")
    assert bool((kl_b.diff(dim=1) > 0).all()), kl_b
    kl_g_om = kls(good, good=good, bad=bad, omega=om, multiplier_order="authors")
    kl_g_paper = kls(good, good=good, bad=bad, omega=om)  # paper: omega pulls to g
    assert bool((kl_g_paper.diff(dim=1) < 0).all()) and not torch.allclose(kl_g_om, kl_g_paper)


def _check_truthful(res, prob, eps, chi, xi, tol=0.1):
    """feasible / status / fallback agree with the exact KLs at the returned multipliers."""
    dyn, cost, prior, good, bad = prob
    M = dyn.M
    assert len(res.status) == M and set(res.status) <= set(STATUSES)
    assert set(res.fallback) <= set(FALLBACKS)
    for t in (res.eta, res.omega, res.nu, res.kl_prior, res.kl_good, res.kl_bad, res.expected_cost):
        assert bool(torch.isfinite(t).all())
    feas = res.ok & (res.kl_prior <= eps * (1 + tol))
    if chi is not None:
        feas &= res.kl_good <= chi * (1 + tol)
    if xi is not None:
        feas &= res.kl_bad >= xi * (1 - tol)
    assert torch.equal(res.feasible, feas)
    for m in range(M):
        assert (res.fallback[m] == "none") == bool(res.feasible[m])
        assert (res.status[m] == "infeasible") == (not bool(res.feasible[m])) or res.status[m] == "eta_unconverged"


@pytest.mark.parametrize("solver", ["batched", "reference"])
@pytest.mark.parametrize("variant", ["dmdgps", "bmdgps"])
def test_swapped_solves_return_with_truthful_flags(solver, variant):
    """Under the swap the KLs need not be monotone in omega and nu: both solvers still return, and
    their flags are those of the exact KLs; the solution they return is the sweep's at the
    multipliers they report."""
    prob = random_problem(M=3, T=30, dX=4, dU=2, seed=3, ref_var=0.3)
    dyn, cost, prior, good, bad = prob
    plain = dualist_update(dyn, cost, prior, eps=5.0)
    kg, kb = kl_divergence(plain.policy, good, dyn), kl_divergence(plain.policy, bad, dyn)
    chi = 0.7 * kg if variant == "dmdgps" else None
    xi = 1.3 * kb
    g = good if variant == "dmdgps" else None
    kw = {} if variant == "dmdgps" else {"cost_good": good}
    f = dualist_update if solver == "batched" else authors_update
    res = f(dyn, cost, prior, g, bad, eps=5.0, chi=chi, xi=xi, max_omega=10.0, max_nu=10.0, infeasible="cap",
            multiplier_order="authors", **kw)
    _check_truthful(res, (dyn, cost, prior, g, bad), 5.0, chi, xi)
    st, bp = evaluate_multipliers(dyn, cost, prior, g, bad, eta=res.eta[:, None], omega=res.omega[:, None],
                                  nu=res.nu[:, None], multiplier_order="authors", **kw)
    torch.testing.assert_close(st["kl_bad"][:, 0], res.kl_bad, rtol=1e-9, atol=0)
    torch.testing.assert_close(bp.pick(torch.zeros(3, dtype=torch.long)).k, res.policy.k, rtol=1e-9, atol=1e-12)
    if variant == "bmdgps":  # the pull to g lowers KL(p || b) here: xi is out of reach, nu ends at its cap
        assert bool((res.nu == 10.0).all()) and not bool(res.feasible.any())


def test_authors_scheme_brackets_eta_and_meets_feasible_bounds():
    """The authors' scheme in the paper's order: without g and b only the eta bracketing runs and
    ends within 10 % of eps; with bounds the batched search meets, the projected Adam ends feasible
    too, at the same constrained solution within the tolerances."""
    prob = random_problem(M=3, T=30, dX=4, dU=2, seed=11, ref_var=0.5)
    dyn, cost, prior, good, bad = prob
    eps = 4.0
    mdgps = authors_update(dyn, cost, prior, eps=eps)
    assert bool(((mdgps.kl_prior - eps).abs() < 0.1 * eps).all()) and mdgps.status == ["eta_only"] * 3
    assert bool((mdgps.omega == 0).all() and (mdgps.nu == 0).all())
    plain = dualist_update(dyn, cost, prior, eps=eps)
    xi = 1.3 * kl_divergence(plain.policy, bad, dyn)
    ref = dualist_update(dyn, cost, prior, None, bad, eps=eps, xi=xi, max_nu=50.0, search="zoom")
    assert bool(ref.feasible.all()) and bool((ref.nu > 0).all())
    res = authors_update(dyn, cost, prior, None, bad, eps=eps, xi=xi, max_nu=50.0)
    _check_truthful(res, (dyn, cost, prior, None, bad), eps, None, xi)
    assert bool(res.feasible.all()) and res.status == ["dualist"] * 3
    assert bool(((res.kl_bad - xi).abs() <= 0.1 * xi).all())  # their two-sided test: active
    torch.testing.assert_close(res.nu, ref.nu, rtol=0.35, atol=0)  # one dual, two tolerances (the zoom's)
    # the authors' Adam stops once KL(p || b) is within 10 % below xi, which is up to 40 % below the
    # optimal nu (the batched solver's at kl_tol 1e-4), approached from below
    exact = dualist_update(dyn, cost, prior, None, bad, eps=eps, xi=xi, max_nu=50.0, kl_tol=1e-4)
    assert bool(exact.feasible.all()) and bool(((exact.kl_bad - xi).abs() <= 1e-4 * xi).all())
    assert bool((res.nu <= exact.nu * 1.01).all()), (res.nu, exact.nu)
    torch.testing.assert_close(res.nu, exact.nu, rtol=0.45, atol=0)
    assert res.n_candidates <= 3 * res.n_passes  # one candidate per condition and pass
    # a slack bound: the first Adam step takes nu to its floor 1e-8, which counts as converged
    slack = authors_update(dyn, cost, prior, None, bad, eps=eps, xi=0.5 * xi / 1.3, max_nu=50.0)
    assert bool((slack.nu == 1e-8).all()) and slack.status == ["eta_only"] * 3 and bool(slack.feasible.all())
    eta_n, omega_n, nu_n = slack.warm_start  # where the scheme ended: the next iteration starts there
    assert bool((nu_n == 1e-8).all()) and bool((omega_n == 0).all()) and bool((eta_n > 0).all())
    e, w, n = res.warm_start  # one Adam step past the policy's multipliers, within the box
    assert bool((n >= 1e-8).all() and (n <= 50.0).all()) and not torch.equal(n, res.nu)
    assert ref.warm_start[2] is ref.nu  # the batched search hands on what it reports


def test_cost_only_references_are_required_and_refused_by_order():
    dyn, cost, prior, good, bad = random_problem(M=1, T=5, dX=3, dU=1, seed=0)
    with pytest.raises(ValueError, match="cost_good: required"):
        dualist_update(dyn, cost, prior, None, bad, eps=1.0, xi=1.0, multiplier_order="authors")
    with pytest.raises(ValueError, match="cost_bad: required"):
        dualist_update(dyn, cost, prior, good, None, eps=1.0, chi=1.0, multiplier_order="authors")
    with pytest.raises(ValueError, match="only with multiplier_order='authors'"):
        dualist_update(dyn, cost, prior, None, bad, eps=1.0, xi=1.0, cost_good=good)
    with pytest.raises(ValueError, match="multiplier_order"):
        dualist_update(dyn, cost, prior, eps=1.0, multiplier_order="swapped")
    with pytest.raises(ValueError, match="infeasible"):
        authors_update(dyn, cost, prior, eps=1.0, infeasible="relax")


def test_the_paper_order_is_unchanged_by_the_option():
    """multiplier_order="paper" (the default) is the solver as before, bit for bit."""
    dyn, cost, prior, good, bad = random_problem(M=2, T=20, dX=4, dU=2, seed=9)
    a = dualist_update(dyn, cost, prior, good, bad, eps=5.0, chi=50.0, xi=100.0)
    b = dualist_update(dyn, cost, prior, good, bad, eps=5.0, chi=50.0, xi=100.0, multiplier_order="paper")
    for n in ("eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad"):
        assert torch.equal(getattr(a, n), getattr(b, n))
    assert math.isfinite(float(a.eta.sum()))
