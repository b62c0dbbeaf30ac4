"""dualist_update: constraints met to tolerance with complementary slackness, infeasibility
reported per condition with a finite fallback, MDGPS / B-MDGPS modes, batched == one at a time."""
import logging

import pytest
import torch

from dgps.lqg import dualist_update, evaluate_multipliers, kl_divergence
from tests.lqg_problems import random_problem


TOL = 0.1
PROB = dict(T=30, dX=4, dU=2, good_shift=0.3, bad_shift=0.3, cost_scale=0.01)


def _kkt_problem(seed, eta0, omega0, nu0, slack_good=(), slack_bad=()):
    """Bounds built from a known multiplier triple: eps, chi, xi are the KLs of its Lagrangian
    minimizer, so that triple is the dual optimum; conditions in slack_good / slack_bad get a
    loose bound (x3 / x1/3) and a zero multiplier, so that constraint must end slack."""
    M = len(eta0)
    prob = random_problem(M=M, seed=seed, **PROB)
    t = lambda v: torch.tensor(v, dtype=torch.float64)[:, None]  # noqa: E731
    st, _ = evaluate_multipliers(*prob, t(eta0), t(omega0), t(nu0))
    assert bool(st["ok"].all())
    eps, chi, xi = (st[n][:, 0].clone() for n in ("kl_prior", "kl_good", "kl_bad"))
    for m in slack_good:
        chi[m] *= 3
    for m in slack_bad:
        xi[m] /= 3
    return prob, eps, chi, xi


def _check_constraints(r, eps, chi, xi):
    assert bool((r.kl_prior <= eps * (1 + TOL)).all()), (r.kl_prior, eps)
    assert bool((r.kl_good <= chi * (1 + TOL)).all()), (r.kl_good, chi)
    assert bool((r.kl_bad >= xi * (1 - TOL)).all()), (r.kl_bad, xi)
    # KL to the prior active when eta is above its floor
    act = r.eta > 1e-6
    assert bool(((r.kl_prior - eps).abs()[act] <= TOL * eps[act]).all())
    # complementary slackness: a positive multiplier has an active constraint
    pos_w = r.omega > 0
    assert bool(((r.kl_good - chi).abs()[pos_w] <= TOL * chi[pos_w]).all())
    pos_n = r.nu > 0
    assert bool(((r.kl_bad - xi).abs()[pos_n] <= TOL * xi[pos_n]).all())


@pytest.mark.parametrize("seed", [0, 1])
def test_dualist_meets_constraints_with_complementary_slackness(seed):
    eta0 = [2.0, 3.0, 4.0, 2.5]
    omega0 = [0.05, 0.0, 0.08, 0.0]
    nu0 = [0.3, 0.4, 0.0, 0.0]
    (dyn, cost, prior, good, bad), eps, chi, xi = _kkt_problem(
        seed, eta0, omega0, nu0, slack_good=(1, 3), slack_bad=(2, 3))
    r = dualist_update(dyn, cost, prior, good, bad, eps=eps, chi=chi, xi=xi)
    assert r.feasible.all() and r.fallback == ["none"] * 4
    _check_constraints(r, eps, chi, xi)
    # slack constraints: multiplier exactly at zero
    assert r.omega[1] == 0 and r.omega[3] == 0
    assert r.nu[2] == 0 and r.nu[3] == 0
    # active ones end active: KL at its bound to the tolerance, nu away from zero (omega[0] = 0.05
    # at the optimum is ill-determined at TOL: with omega = 0, KL(p || g) can already sit within TOL
    # above chi, so the default search may stop there)
    for kl, bound, m in ((r.kl_good, chi, 0), (r.kl_bad, xi, 0), (r.kl_bad, xi, 1)):
        assert abs(float(kl[m] / bound[m]) - 1) <= TOL, (m, kl[m], bound[m])
    assert r.nu[0] > 0 and r.nu[1] > 0
    # solved tightly, every active multiplier is away from zero: the planted ones, to 1e-3
    tight = dualist_update(dyn, cost, prior, good, bad, eps=eps, chi=chi, xi=xi, kl_tol=1e-3)
    assert tight.fallback == ["none"] * 4
    assert tight.omega[0] > 0 and tight.nu[0] > 0 and tight.nu[1] > 0
    torch.testing.assert_close(tight.omega[[0, 2]], torch.tensor([0.05, 0.08], dtype=torch.float64), rtol=1e-3, atol=0)
    torch.testing.assert_close(tight.nu[0], torch.tensor(0.3, dtype=torch.float64), rtol=1e-3, atol=0)
    # the reported KLs are those of the returned policy
    torch.testing.assert_close(r.kl_good, kl_divergence(r.policy, good, dyn))
    assert r.n_passes >= 2


@pytest.mark.parametrize("caps", [(0.1, 2.0), (1e4, 1e4)])
@pytest.mark.parametrize("seed", [0, 3])
def test_small_multipliers_are_found_under_large_caps(seed, caps):
    """Known optima with multipliers from 0.005 to 0.5, at the mild bounds' tolerance 0.02:
    whatever the caps (the authors' 0.1 / 2, the mild bounds' 1e4), every condition is
    feasible and the optimum's active constraints end active to the tolerance (KL within 2 % of
    the bound, not overshooting it; the multipliers themselves are ill-determined at that
    tolerance, so they are not compared). A zoom on the multipliers themselves cannot place a
    point below cap / 2^rounds (39 at 1e4): it overshot chi and xi there by 5-30 % and called
    condition 3's feasible bounds infeasible."""
    tol = 0.02
    eta0 = [2.0, 3.0, 4.0, 2.5]
    omega0 = [0.05, 0.0, 0.08, 0.005]
    nu0 = [0.3, 0.4, 0.0, 0.01]
    omega0 = [min(w, caps[0] * 0.9) for w in omega0]
    (dyn, cost, prior, good, bad), eps, chi, xi = _kkt_problem(seed, eta0, omega0, nu0, slack_good=(1,),
                                                               slack_bad=(2,))
    r = dualist_update(dyn, cost, prior, good, bad, eps=eps, chi=chi, xi=xi, max_omega=caps[0],
                       max_nu=caps[1], kl_tol=tol, infeasible="cap")
    assert bool(r.feasible.all()) and r.fallback == ["none"] * 4, (r.fallback, r.omega, r.nu)
    assert bool(((r.kl_prior - eps).abs() <= tol * eps).all())
    assert bool((r.kl_good <= chi * (1 + tol)).all()) and bool((r.kl_bad >= xi * (1 - tol)).all())
    for m, (w, n) in enumerate(zip(omega0, nu0)):
        if w > 0:
            assert abs(float(r.kl_good[m] / chi[m]) - 1) <= tol, (m, r.kl_good[m], chi[m])
        if n > 0:
            assert abs(float(r.kl_bad[m] / xi[m]) - 1) <= tol, (m, r.kl_bad[m], xi[m])
    assert r.omega[1] == 0 and r.nu[2] == 0  # the slack ones


def test_mdgps_and_bmdgps_modes():
    (dyn, cost, prior, good, bad), eps, chi, xi = _kkt_problem(
        2, [2.0, 3.0, 1.0], [0.0, 0.0, 0.0], [0.3, 0.0, 0.2], slack_bad=(1,))
    r = dualist_update(dyn, cost, prior, eps=eps)
    assert r.feasible.all() and bool((r.omega == 0).all()) and bool((r.nu == 0).all())
    assert bool(((r.kl_prior - eps).abs() <= TOL * eps).all())
    assert bool((r.kl_good == 0).all()) and bool((r.kl_bad == 0).all())  # not given: zeros
    assert r.n_passes <= 6
    rb = dualist_update(dyn, cost, prior, bad=bad, eps=eps, xi=xi)
    assert rb.feasible.all() and bool((rb.omega == 0).all())
    _check_constraints(rb, eps, torch.full_like(eps, float("inf")), xi)
    assert rb.nu[1] == 0 and rb.nu[0] > 0 and rb.nu[2] > 0


def test_warm_start_reaches_same_eta_in_fewer_passes():
    (dyn, cost, prior, *_), eps, _, _ = _kkt_problem(3, [2.0, 5.0], [0.0, 0.0], [0.0, 0.0])
    cold = dualist_update(dyn, cost, prior, eps=eps)
    warm = dualist_update(dyn, cost, prior, eps=eps, eta_init=cold.eta)
    assert warm.n_passes <= cold.n_passes
    assert bool(((warm.kl_prior - eps).abs() <= TOL * eps).all())
    torch.testing.assert_close(warm.eta, cold.eta, rtol=0.2, atol=0)


def test_infeasible_conditions_reported_exactly(caplog):
    (dyn, cost, prior, good, bad), eps, chi, xi = _kkt_problem(
        4, [2.0, 3.0, 4.0], [0.05, 0.0, 0.0], [0.3, 0.2, 0.0], slack_good=(1, 2), slack_bad=(2,))
    xi = xi.clone()
    xi[1] = 1e6  # KL to bad can never reach this with nu <= 2
    with caplog.at_level(logging.WARNING, logger="dgps.lqg.dual"):
        r = dualist_update(dyn, cost, prior, good, bad, eps=eps, chi=chi, xi=xi)
    assert r.feasible.tolist() == [True, False, True]
    assert r.fallback == ["none", "drop_bad", "none"]
    assert "condition 1 infeasible" in caplog.text
    for v in (r.eta, r.omega, r.nu, r.kl_prior, r.kl_good, r.kl_bad, r.policy.K, r.policy.cov):
        assert bool(torch.isfinite(v).all())
    # the fallback for condition 1 keeps the prior and good constraints
    assert r.kl_prior[1] <= eps[1] * (1 + TOL) and r.kl_good[1] <= chi[1] * (1 + TOL)
    assert r.nu[1] == 0


def test_batched_equals_one_at_a_time():
    (dyn, cost, prior, good, bad), eps, chi, xi = _kkt_problem(
        5, [2.0, 3.0, 4.0], [0.05, 0.0, 0.08], [0.3, 0.2, 0.0], slack_good=(1,), slack_bad=(2,))
    r = dualist_update(dyn, cost, prior, good, bad, eps=eps, chi=chi, xi=xi)
    for m in range(3):
        s = lambda o: o.select(m)  # noqa: E731
        r1 = dualist_update(s(dyn), s(cost), s(prior), s(good), s(bad), eps=eps[m:m + 1],
                            chi=chi[m:m + 1], xi=xi[m:m + 1])
        for n in ("eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad"):
            torch.testing.assert_close(getattr(r1, n), getattr(r, n)[m:m + 1], rtol=1e-7,
                                       atol=1e-10)
        torch.testing.assert_close(r1.policy.K, r.policy.K[m:m + 1], rtol=1e-7, atol=1e-10)
        assert r1.fallback == [r.fallback[m]]


def test_bad_arguments_raise():
    dyn, cost, prior, good, bad = random_problem(M=2, **PROB)
    with pytest.raises(ValueError, match="^chi:"):
        dualist_update(dyn, cost, prior, good, eps=1.0)
    with pytest.raises(ValueError, match="^eps:"):
        dualist_update(dyn, cost, prior, eps=torch.ones(3))
    with pytest.raises(ValueError, match="^eps:"):
        dualist_update(dyn, cost, prior, eps=0.0)
    with pytest.raises(ValueError, match="^good:"):
        dualist_update(dyn, cost, prior, good.select([0]), eps=1.0, chi=1.0)
    with pytest.raises(ValueError, match="^n_eta_warm, warm_eta_decades:"):
        dualist_update(dyn, cost, prior, eps=1.0, n_eta_warm=1)


def test_chunked_sweeps_equal_one_batch():
    """max_candidates splits a sweep over conditions (bounded memory) without changing results."""
    (dyn, cost, prior, good, bad), eps, chi, xi = _kkt_problem(
        6, [2.0, 3.0, 4.0], [0.05, 0.0, 0.0], [0.3, 0.2, 0.0], slack_good=(1,))
    r = dualist_update(dyn, cost, prior, good, bad, eps=eps, chi=chi, xi=xi)
    rc = dualist_update(dyn, cost, prior, good, bad, eps=eps, chi=chi, xi=xi, max_candidates=10)
    assert rc.n_passes == r.n_passes
    for n in ("eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad"):
        torch.testing.assert_close(getattr(rc, n), getattr(r, n), rtol=1e-7, atol=1e-10)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    (dyn, cost, prior, good, bad), eps, chi, xi = _kkt_problem(
        7, [2.0, 3.0], [0.05, 0.0], [0.3, 0.2], slack_good=(1,))
    r = dualist_update(dyn, cost, prior, good, bad, eps=eps, chi=chi, xi=xi)
    g = [o.to("cuda") for o in (dyn, cost, prior, good, bad)]
    rg = dualist_update(*g, eps=eps.cuda(), chi=chi.cuda(), xi=xi.cuda())
    assert rg.policy.K.is_cuda and rg.fallback == r.fallback
    for n in ("eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad"):
        torch.testing.assert_close(getattr(rg, n).cpu(), getattr(r, n), rtol=1e-6, atol=1e-9)


def test_cap_fallback_maximizes_dual_within_caps():
    """An unreachable chi: "cap" keeps omega at its cap (the dual keeps rising in omega), finite, feasible=False."""
    from tests.lqg_problems import random_problem

    dyn, cost, prior, good, _ = random_problem(M=2, T=8, dX=3, dU=2, seed=11)
    chi = torch.tensor([1e-6, 1e-6], dtype=torch.float64)  # no distribution is that close to good
    # a tight tolerance: both end at KL_prior = eps, so that the comparison of KL_good below is not
    # decided by where within 10 % of eps each search stopped
    kw = dict(eps=2.0, chi=chi, max_omega=0.1, kl_tol=0.01)
    capped = dualist_update(dyn, cost, prior, good=good, infeasible="cap", **kw)
    relaxed = dualist_update(dyn, cost, prior, good=good, infeasible="relax", **kw)
    assert capped.fallback == ["capped", "capped"] and not capped.feasible.any()
    assert torch.allclose(capped.omega, torch.full_like(capped.omega, 0.1), rtol=0.3)
    assert relaxed.omega.eq(0).all() and relaxed.fallback == ["drop_good_bad"] * 2
    # pushing towards good lowers KL(p||good) relative to ignoring it
    assert (capped.kl_good < relaxed.kl_good).all()
    for t in (capped.policy.K, capped.policy.k, capped.policy.cov, capped.kl_prior, capped.kl_good):
        assert torch.isfinite(t).all()


def test_cap_fallback_batched_equals_one_at_a_time_and_satisfies_box_kkt():
    """Mixed batch: conditions stop at different rounds; each result is that of its own solve."""
    from tests.lqg_problems import random_problem

    dyn, cost, prior, good, bad = random_problem(M=3, T=8, dX=3, dU=2, seed=5)
    chi = torch.tensor([1e-6, 1e-6, 1e-6], dtype=torch.float64)
    xi = torch.tensor([1e-3, 1e6, 1e-3], dtype=torch.float64)  # condition 1: bad bound unreachable too
    kw = dict(eps=2.0, max_omega=0.1, max_nu=2.0, infeasible="cap")
    full = dualist_update(dyn, cost, prior, good, bad, chi=chi, xi=xi, **kw)
    for m in range(3):
        one = dualist_update(dyn.select([m]), cost.select([m]), prior.select([m]), good.select([m]),
                             bad.select([m]), chi=chi[m:m + 1], xi=xi[m:m + 1], **kw)
        for a in ("eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad"):
            assert torch.allclose(getattr(full, a)[m:m + 1], getattr(one, a), rtol=1e-9, atol=0), (m, a)
    # box KKT: omega pushed to its cap (KL_good > chi), nu at its cap only where xi is unreachable
    assert torch.equal(full.omega, torch.full((3,), 0.1, dtype=torch.float64))
    assert full.nu[1] == 2.0 and full.kl_bad[1] < xi[1]
    assert (full.nu[[0, 2]] == 0).all() and (full.kl_bad[[0, 2]] >= xi[[0, 2]]).all()


@pytest.mark.parametrize("infeasible", ["relax", "cap"])
def test_condition_blocks_equal_one_batch(infeasible):
    """condition_block solves consecutive blocks of conditions (bounded memory at large M): the
    same multipliers, KLs, policies, fallbacks and statuses as one batch; passes add up."""
    (dyn, cost, prior, good, bad), eps, chi, xi = _kkt_problem(
        8, [2.0, 3.0, 4.0, 1.5, 2.5], [0.05, 0.0, 0.08, 0.0, 0.03], [0.3, 0.2, 0.0, 0.0, 0.1],
        slack_good=(1,), slack_bad=(2,))
    chi = chi.clone()
    chi[3] = 1e-6  # unreachable: condition 3 takes the fallback
    kw = dict(eps=eps, chi=chi, xi=xi, infeasible=infeasible,
              eta_init=torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0], dtype=torch.float64))
    one = dualist_update(dyn, cost, prior, good, bad, condition_block=5, **kw)
    blk = dualist_update(dyn, cost, prior, good, bad, condition_block=2, **kw)
    assert one.fallback[3] != "none" and blk.fallback == one.fallback and blk.status == one.status
    for n in ("eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad", "expected_cost"):
        torch.testing.assert_close(getattr(blk, n), getattr(one, n), rtol=1e-12, atol=0)
    for n in ("K", "k", "cov", "chol", "inv_cov", "logdet"):
        torch.testing.assert_close(getattr(blk.policy, n), getattr(one.policy, n), rtol=1e-12, atol=0)
    assert torch.equal(blk.feasible, one.feasible) and torch.equal(blk.ok, one.ok)
    assert blk.n_passes > one.n_passes  # three blocks' sweeps, one after another
    with pytest.raises(ValueError, match="^condition_block:"):
        dualist_update(dyn, cost, prior, good, bad, condition_block=0, **kw)


def _warm_problem():
    """Five conditions: the dualist optimum (0, 1, 2), and chi unreachable (3, 4: box corner)."""
    (dyn, cost, prior, good, bad), eps, chi, xi = _kkt_problem(
        9, [2.0, 3.0, 4.0, 1.5, 2.5], [0.05, 0.0, 0.08, 0.0, 0.03], [0.3, 0.2, 0.0, 0.0, 0.1],
        slack_good=(1,), slack_bad=(2,))
    chi = chi.clone()
    chi[3:] = 1e-6
    return (dyn, cost, prior, good, bad), dict(eps=eps, chi=chi, xi=xi, infeasible="cap")


@pytest.mark.parametrize("search", ["zoom", "newton"])
def test_warm_pair_at_the_solution_is_kept_after_one_eta_search(search):
    """The previous (omega, nu) at a KKT / box-KKT point: the zoom's step 0 certifies and keeps it
    after one eta-search, with a fraction of the cold solve's LQG passes; the Newton search starts
    from it (step 2's second start) and certifies it too, in fewer passes than from the eta-only
    point. Either way the result meets the same conditions as the cold solve's."""
    prob, kw = _warm_problem()
    kw = dict(kw, search=search)
    cold = dualist_update(*prob, **kw)
    assert cold.fallback == ["none"] * 3 + ["capped"] * 2
    warm = dualist_update(*prob, **kw, eta_init=cold.eta * 1.5, omega_init=cold.omega, nu_init=cold.nu)
    if search == "zoom":
        assert torch.equal(warm.omega, cold.omega) and torch.equal(warm.nu, cold.nu)
        assert warm.n_candidates * 2 < cold.n_candidates, (warm.n_candidates, cold.n_candidates)
    else:
        assert warm.n_candidates < cold.n_candidates, (warm.n_candidates, cold.n_candidates)
    assert warm.fallback == cold.fallback and warm.status == cold.status
    assert torch.equal(warm.feasible, cold.feasible)
    eps, chi, xi = kw["eps"], kw["chi"], kw["xi"]
    _check_constraints(_Sel(warm, [0, 1, 2]), eps[:3], chi[:3], xi[:3])
    assert bool(((warm.kl_prior - eps).abs() <= TOL * eps).all())
    # conditions 3-4: omega at its cap pushed up by KL_good > chi, nu at a bound its gradient pushes
    assert bool((warm.omega[3:] == 0.1).all()) and bool((warm.kl_good[3:] > chi[3:]).all())
    g_nu = xi[3:] - warm.kl_bad[3:]
    assert bool((((warm.nu[3:] <= 0) & (g_nu <= TOL * xi[3:])) | ((warm.nu[3:] >= 2.0) & (g_nu >= -TOL * xi[3:]))
                 | (g_nu.abs() <= TOL * xi[3:])).all())
    # the reported KLs are the returned policy's
    torch.testing.assert_close(warm.kl_good, kl_divergence(warm.policy, prob[3], prob[0]))


def test_stale_warm_pair_is_never_kept():
    """The zoom's step 0: a warm pair that fails its certificate changes nothing: those conditions
    get exactly the cold solve's result (steps 1-3 on them alone), the certified ones theirs. (The
    Newton search only starts from the warm pair and certifies where it ends:
    test_stale_warm_pair_only_moves_newtons_start.)"""
    prob, kw = _warm_problem()
    kw = dict(kw, search="zoom")
    cold = dualist_update(*prob, **kw)
    assert cold.status[:3] == ["dualist", "dualist", "eta_only"]
    stale_w, stale_n = cold.omega.clone(), cold.nu.clone()
    # pairs that are not the optimum: 0 has omega and nu inside the box, 1 nu at its cap, 2 none
    stale_w[:3] = torch.tensor([0.0, 0.1, 0.1], dtype=torch.float64)
    stale_n[:3] = torch.tensor([2.0, 0.0, 2.0], dtype=torch.float64)
    for infeasible in ("cap", "relax"):
        k = dict(kw, infeasible=infeasible)
        ref = dualist_update(*prob, **k)
        warm = dualist_update(*prob, **k, omega_init=stale_w, nu_init=stale_n)
        # "relax" never keeps an infeasible pair, so the capped pairs of 3-4 are stale there too
        for m in (0, 1, 2) if infeasible == "cap" else range(5):
            for n in ("eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad"):
                torch.testing.assert_close(getattr(warm, n)[m], getattr(ref, n)[m], rtol=1e-9, atol=1e-12)
            assert warm.status[m] == ref.status[m] and warm.fallback[m] == ref.fallback[m]
        assert warm.fallback == ref.fallback
        if infeasible == "relax":
            assert warm.fallback[3:] == ["drop_good_bad"] * 2


def test_stale_warm_pair_only_moves_newtons_start():
    """The Newton search from a stale warm pair ends where the cold one does, to the tolerance:
    the same fallbacks and statuses, the constraints met, the prior bound active."""
    prob, kw = _warm_problem()
    cold = dualist_update(*prob, **kw)
    stale_w, stale_n = cold.omega.clone(), cold.nu.clone()
    stale_w[:3] = torch.tensor([0.0, 0.1, 0.1], dtype=torch.float64)
    stale_n[:3] = torch.tensor([2.0, 0.0, 2.0], dtype=torch.float64)
    warm = dualist_update(*prob, **kw, omega_init=stale_w, nu_init=stale_n)
    assert warm.fallback == cold.fallback and warm.status == cold.status
    eps, chi, xi = kw["eps"], kw["chi"], kw["xi"]
    _check_constraints(_Sel(warm, [0, 1, 2]), eps[:3], chi[:3], xi[:3])
    assert bool(((warm.kl_prior - eps).abs() <= TOL * eps).all())
    torch.testing.assert_close(warm.expected_cost, cold.expected_cost, rtol=0.05, atol=0)


def test_warm_pair_needs_good_or_bad():
    """MDGPS (no good, no bad): omega_init / nu_init are ignored, the result is the plain one."""
    prob, kw = _warm_problem()
    a = dualist_update(*prob[:3], eps=kw["eps"])
    b = dualist_update(*prob[:3], eps=kw["eps"], omega_init=0.05, nu_init=1.0)
    assert torch.equal(a.eta, b.eta) and a.n_candidates == b.n_candidates
    assert bool((b.omega == 0).all()) and bool((b.nu == 0).all())


class _Sel:
    """The conditions `idx` of a result, for _check_constraints."""

    def __init__(self, r, idx):
        for n in ("eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad"):
            setattr(self, n, getattr(r, n)[idx])


@pytest.mark.parametrize("infeasible,fallback", [("cap", "capped"), ("relax", "drop_good_bad")])
def test_prior_bound_out_of_reach_stops_the_search(infeasible, fallback):
    """KL_prior > eps even at max_eta: the eta-search stops once it has evaluated max_eta and
    the zoom is skipped (no pair can meet eps either); the condition falls back with
    omega = nu = 0, and the other conditions are solved as on their own."""
    (dyn, cost, prior, good, bad), eps, chi, xi = _kkt_problem(
        10, [2.0, 3.0, 4.0], [0.05, 0.0, 0.08], [0.3, 0.2, 0.0], slack_good=(1,), slack_bad=(2,))
    eps = eps.clone()
    eps[1] = 1e-4  # KL_prior is 1.9e-3 at eta = 10
    kw = dict(max_eta=10.0, infeasible=infeasible)
    r = dualist_update(dyn, cost, prior, good, bad, eps=eps, chi=chi, xi=xi, **kw)
    assert r.fallback[1] == fallback and r.status[1] == "infeasible" and not bool(r.feasible[1])
    assert r.omega[1] == 0 and r.nu[1] == 0 and r.kl_prior[1] > eps[1]
    torch.testing.assert_close(r.eta[1], torch.tensor(10.0, dtype=torch.float64))
    s = lambda o: o.select([1])  # noqa: E731
    one = dualist_update(s(dyn), s(cost), s(prior), s(good), s(bad), eps=eps[1:2], chi=chi[1:2],
                         xi=xi[1:2], **kw)
    assert one.n_passes <= 3, one.n_passes  # the first grid reaches max_eta; then the final sweep
    for m in (0, 2):
        s = lambda o: o.select([m])  # noqa: E731
        one = dualist_update(s(dyn), s(cost), s(prior), s(good), s(bad), eps=eps[m:m + 1],
                             chi=chi[m:m + 1], xi=xi[m:m + 1], **kw)
        assert one.fallback == [r.fallback[m]] and one.status == [r.status[m]]
        for n in ("eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad"):
            torch.testing.assert_close(getattr(one, n)[0], getattr(r, n)[m], rtol=1e-9, atol=1e-12)


def test_zoom_searches_each_converged_pair_once(monkeypatch):
    """The eta-only pair (0, 0) is round 1's corner and corners recur between rounds: each
    (condition, omega, nu) gets one converged eta-search, and the cache changes no result."""
    import dgps.lqg.dual as dual
    from bench.lqg import make_problem

    prob, eps, chi, xi = make_problem(4, "cpu")
    searched = []
    real = dual._eta_search

    def spy(p, omega, nu, lo, hi, opt, first_uniform=True, active=None):
        r = real(p, omega, nu, lo, hi, opt, first_uniform, active)
        live = torch.ones_like(omega, dtype=torch.bool) if active is None else active
        for i, j in torch.nonzero(live & r["converged"]).tolist():
            searched.append((int(p._root_idx[i]), float(omega[i, j]), float(nu[i, j])))
        return r

    monkeypatch.setattr(dual, "_eta_search", spy)
    res = dualist_update(*prob, eps, chi, xi, search="zoom")
    assert len(searched) == len(set(searched))
    assert sum(1 for s in searched if s[1:] == (0.0, 0.0)) == 4  # step 1 only
    assert any(s[1:] != (0.0, 0.0) for s in searched)  # the zoom ran

    searched.clear()
    monkeypatch.setattr(dual._PairCache, "lookup", lambda self, w, n: (
        torch.zeros_like(w, dtype=torch.bool), torch.zeros_like(w, dtype=torch.long)))
    plain = dualist_update(*prob, eps, chi, xi, search="zoom")
    assert len(searched) > len(set(searched))  # without the cache pairs are searched again
    assert plain.n_candidates > res.n_candidates
    for n in ("eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad"):
        torch.testing.assert_close(getattr(res, n), getattr(plain, n), rtol=0.1, atol=1e-9)
    assert bool(res.feasible.all()) and bool(plain.feasible.all())


def test_eta_search_extrapolates_from_the_upper_end_when_the_lower_fails():
    """At nu = 2 the first bracket's lower candidates fail (Q_uu not PD): the next candidates
    come from the upper end's KL (slopes -2 ... -3 in log-log), which brackets the root in one
    sweep; bisecting the failed range needed a sweep more (4 in all on this problem)."""
    import math

    import dgps.lqg.dual as dual
    from bench.lqg import make_problem

    prob, eps, chi, xi = make_problem(4, "cpu")
    p = dual._Problem(*prob, eps, chi, xi, backend="auto")
    omega = torch.zeros(4, 1, dtype=torch.float64)
    nu = torch.full_like(omega, 2.0)
    lo = torch.full_like(omega, math.log(0.235))
    hi = torch.full_like(omega, math.log(23.5))
    opt = dict(n_eta=3, kl_tol=0.1, min_eta=1e-8, max_eta=1e16, max_eta_sweeps=12,
               max_candidates=0)
    r = dual._eta_search(p, omega, nu, lo, hi, opt)
    assert bool(r["converged"].all())
    assert bool(((r["kl_prior"][:, 0] - eps).abs() <= 0.1 * eps).all())
    first = p._evaluate(torch.tensor([[0.235, 2.35]], dtype=torch.float64).expand(4, 2),
                        torch.zeros(4, 2, dtype=torch.float64),
                        torch.full((4, 2), 2.0, dtype=torch.float64), torch.arange(4), False)[0]
    assert not bool(first["ok"].any())  # the case tested: only the upper end has a KL
    assert p.counter[0] <= 3


def test_newton_finds_the_planted_optimum():
    """bench.lqg's planted problem (T = 500, dX = 12, dU = 3; all three constraints active at a
    known (eta, omega, nu)). At the default tolerance both searches end certified feasible (how
    many sweeps each takes on the loop's own problems: bench.lqg). At kl_tol = 1e-3 the Newton
    search ends at the planted multipliers (to 1e-3) and the planted expected cost where the
    optimum is well determined (conditions 0, 2, 3; on condition 1 omega and nu act nearly alike
    and neither search pins the pair down at that tolerance)."""
    from bench.lqg import ETA0, NU0, OMEGA0, make_problem

    prob, eps, chi, xi = make_problem(4, "cpu")
    newton = dualist_update(*prob, eps, chi, xi, search="newton")
    zoom = dualist_update(*prob, eps, chi, xi, search="zoom")
    for r in (newton, zoom):
        assert r.feasible.all() and r.status == ["dualist"] * 4
        _check_constraints(r, eps, chi, xi)

    rep = lambda v: torch.tensor([v[i % len(v)] for i in range(4)], dtype=torch.float64)  # noqa: E731
    planted, _ = evaluate_multipliers(*prob, rep(ETA0)[:, None], rep(OMEGA0)[:, None], rep(NU0)[:, None])
    assert torch.allclose(planted["kl_prior"][:, 0], eps)  # make_problem kept every planted eta
    tight = dualist_update(*prob, eps, chi, xi, search="newton", kl_tol=1e-3)
    well = [0, 2, 3]
    assert tight.feasible[well].all()
    torch.testing.assert_close(tight.expected_cost[well], planted["cost"][well, 0], rtol=1e-3, atol=0)
    for got, want in ((tight.eta, rep(ETA0)), (tight.omega, rep(OMEGA0)), (tight.nu, rep(NU0))):
        torch.testing.assert_close(got[well], want[well], rtol=1e-3, atol=1e-6)


def test_newton_hands_uncertified_conditions_to_the_zoom(monkeypatch):
    """A condition the Newton search does not certify within its sweeps is solved by the zoom, to
    the zoom's own result (the zoom starts from step 1's solution either way)."""
    import dgps.lqg.dual as dual
    from bench.lqg import make_problem

    prob, eps, chi, xi = make_problem(3, "cpu", T=60)
    zoom = dualist_update(*prob, eps, chi, xi, search="zoom")
    monkeypatch.setattr(dual, "NEWTON_MAX_SWEEPS", 0)  # the Jacobian sweep only: nothing certified
    both = dualist_update(*prob, eps, chi, xi, search="newton")
    for n in ("eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad"):
        torch.testing.assert_close(getattr(both, n), getattr(zoom, n), rtol=0, atol=0)
    assert both.status == zoom.status and both.fallback == zoom.fallback
    assert both.n_passes == zoom.n_passes + 1  # the zoom's sweeps after Newton's one


@pytest.mark.parametrize("search", ["newton", "zoom"])
def test_unknown_search_is_refused_and_both_searches_agree_on_the_capped_regime(search):
    """With chi out of reach within small caps both searches stop at the box maximizer (omega at
    its cap) and report it as capped; an unknown search name is refused."""
    prob = random_problem(M=2, seed=5, **PROB)
    dyn, cost, prior, good, bad = prob
    plain = dualist_update(dyn, cost, prior, eps=2.0)
    chi = 0.2 * kl_divergence(plain.policy, good, dyn)
    xi = 0.5 * kl_divergence(plain.policy, bad, dyn)  # slack
    r = dualist_update(dyn, cost, prior, good, bad, eps=2.0, chi=chi, xi=xi, max_omega=0.05,
                       infeasible="cap", search=search)
    assert r.fallback == ["capped"] * 2 and not bool(r.feasible.any())
    assert bool((r.omega == 0.05).all()) and bool((r.nu == 0).all())
    assert bool(((r.kl_prior - 2.0).abs() <= TOL * 2.0).all())
    with pytest.raises(ValueError, match="search"):
        dualist_update(dyn, cost, prior, good, bad, eps=2.0, chi=chi, xi=xi, search="bfgs")


def test_plain_eta_spares_step_one_and_a_wrong_one_changes_nothing():
    """plain_eta (the relative bounds' plain step already solved the eta-only problem): step 1 is one
    candidate per condition, the result meets the same conditions in fewer passes; an eta that does
    not meet eps is not trusted, and the result is exactly the one without it."""
    from bench.lqg import make_problem

    prob, eps, chi, xi = make_problem(3, "cpu", T=60)
    plain = dualist_update(*prob[:3], eps=eps)
    ref = dualist_update(*prob, eps, chi, xi)
    known = dualist_update(*prob, eps, chi, xi, plain_eta=plain.eta)
    assert known.n_candidates < ref.n_candidates and known.status == ref.status
    _check_constraints(known, eps, chi, xi)
    wrong = dualist_update(*prob, eps, chi, xi, plain_eta=plain.eta * 100)
    for n in ("eta", "omega", "nu", "kl_prior", "kl_good", "kl_bad"):
        torch.testing.assert_close(getattr(wrong, n), getattr(ref, n), rtol=0, atol=0)
    assert wrong.n_passes == ref.n_passes + 1  # the one sweep that checked it
