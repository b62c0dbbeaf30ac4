"""Dualist bound schemes (dgps/algo/dualist_bounds.py): the KL's scales in closed form, relative bounds
that bind and are met (or reported infeasible), the adaptive rule, the activity flags, and the
loop's metrics."""
import csv
import math

import pytest
import torch

from dgps.config import ConfigError
from dgps.algo.dualist_bounds import (GAP_MIN_BAD, GAP_MIN_GOOD, BoundState, adapt_relative_bounds, constraint_activity, constraint_scales,
                                 dualist_bounds, gap_floors)
from dgps.lqg import LinearGaussianPolicy, dualist_update
from dgps.lqg.dual import KL_TOL
from dgps.lqg.kl import kl_divergence
from tests.lqg_problems import random_problem
from dgps.run.runner import run
from tests.loop_helpers import small_config

F64 = torch.float64


def _with_cov(p: LinearGaussianPolicy, c: float) -> LinearGaussianPolicy:
    eye = torch.eye(p.dU, dtype=F64).expand(p.M, p.T, p.dU, p.dU)
    return LinearGaussianPolicy(p.K.clone(), p.k.clone(), c * eye.contiguous())


def test_kl_floor_from_the_covariances_alone_in_closed_form():
    """Same means, Sigma_p = s I against Sigma_q = c I: KL = 0.5 T dU (s/c - 1 - log(s/c)), all of it
    in the covariance part (the size of the authors' KL to g: s = 0.5, c = 0.03)."""
    dyn, _, prior, _, _ = random_problem(M=2, T=20, dX=4, dU=3, seed=1)
    s, c = 0.5, 0.03
    p, q = _with_cov(prior, s), _with_cov(prior, c)
    parts = constraint_scales(p, q, dyn)
    expect = 0.5 * 20 * 3 * (s / c - 1 - math.log(s / c))
    assert torch.allclose(parts["covariance"], torch.full((2,), expect, dtype=F64), rtol=1e-12)
    assert torch.allclose(parts["mean"], torch.zeros(2, dtype=F64), atol=1e-12)
    assert torch.allclose(parts["feedback"], torch.zeros(2, dtype=F64), atol=1e-12)
    assert torch.allclose(parts["total"], kl_divergence(p, q, dyn), rtol=1e-12)


def test_kl_split_sums_to_the_kl_for_different_means_and_gains():
    dyn, _, prior, good, _ = random_problem(M=3, T=25, seed=2)
    parts = constraint_scales(prior, good, dyn)
    assert bool((parts["mean"] > 0).all()) and bool((parts["feedback"] > 0).all())
    assert torch.allclose(parts["total"], kl_divergence(prior, good, dyn), rtol=1e-10)


def test_fixed_bounds_are_the_authors_totals():
    dyn, _, prior, good, bad = random_problem(M=3, T=25, seed=0)
    chi, xi = dualist_bounds("fixed", T=25, chi=0.4, xi=60.0, reference=prior, dynamics=dyn, good=good, bad=bad)
    assert torch.equal(chi, torch.full((3,), 10.0, dtype=F64)) and torch.equal(xi, torch.full((3,), 1500.0, dtype=F64))
    chi, xi = dualist_bounds("fixed", T=25, chi=0.4, xi=60.0, reference=prior, dynamics=dyn, good=None, bad=bad)
    assert chi is None and xi is not None
    with pytest.raises(ValueError, match="algo.dualist_bounds"):
        dualist_bounds("sometimes", T=25, chi=0.4, xi=60.0, reference=prior, dynamics=dyn, good=good, bad=bad)


def _problem():
    dyn, cost, prior, good, bad = random_problem(M=4, T=30, seed=3, good_shift=1.0, bad_shift=0.3)
    return dyn, cost, prior, good, bad


def _relative_good_problem():
    """The planted problem, eps with room to move most of the way to g, the plain MDGPS step and
    chi = 0.7 KL(p_plain || g)."""
    dyn, cost, prior, good, _ = _problem()
    eps = 0.5 * kl_divergence(good, prior, dyn)
    plain = dualist_update(dyn, cost, prior, eps=eps)
    chi, _ = dualist_bounds("relative", T=30, chi=0.4, xi=60.0, reference=plain.policy, dynamics=dyn, good=good,
                            bad=None, chi_rel=0.7)
    return dyn, cost, prior, good, eps, plain, chi


def test_relative_good_bound_binds_and_is_met():
    """chi = chi_rel KL(p_plain || g), p_plain the MDGPS step: binding by construction, and met."""
    dyn, cost, prior, good, eps, plain, chi = _relative_good_problem()
    assert torch.allclose(chi, 0.7 * kl_divergence(plain.policy, good, dyn))
    res = dualist_update(dyn, cost, prior, good, eps=eps, chi=chi, max_omega=1e4, infeasible="cap")
    act = constraint_activity(res.kl_good, chi, res.omega, res.kl_bad, None, res.nu, 1e4, 2.0)
    assert bool(act["good_active"].all()) and bool(act["good_met"].all()) and not bool(act["good_capped"].any())
    assert bool(res.feasible.all())
    assert torch.allclose(res.kl_good, kl_divergence(res.policy, good, dyn), rtol=1e-8)
    assert bool((res.kl_good <= 1.1 * chi).all())
    assert bool((res.kl_prior <= 1.1 * eps).all())  # still inside the trust region


def test_relative_good_bound_out_of_reach_is_reported_infeasible_and_capped():
    dyn, cost, prior, good, eps, _, chi = _relative_good_problem()
    res = dualist_update(dyn, cost, prior, good, eps=eps, chi=chi, max_omega=1e-6, infeasible="cap")
    act = constraint_activity(res.kl_good, chi, res.omega, res.kl_bad, None, res.nu, 1e-6, 2.0)
    assert not bool(res.feasible.any())
    assert bool(act["good_capped"].all()) and not bool(act["good_met"].any())
    assert all(f == "capped" for f in res.fallback)


def test_relative_bad_bound_binds_and_is_met():
    dyn, cost, prior, _, bad = _problem()
    eps = 0.05 * kl_divergence(prior, bad, dyn)
    plain = dualist_update(dyn, cost, prior, eps=eps)
    _, xi = dualist_bounds("relative", T=30, chi=0.4, xi=60.0, reference=plain.policy, dynamics=dyn, good=None,
                           bad=bad, xi_rel=1.2)
    assert torch.allclose(xi, 1.2 * kl_divergence(plain.policy, bad, dyn))
    res = dualist_update(dyn, cost, prior, None, bad, eps=eps, xi=xi, max_nu=1e4, infeasible="cap")
    act = constraint_activity(res.kl_good, None, res.omega, res.kl_bad, xi, res.nu, 0.1, 1e4)
    assert bool(act["bad_met"].all()) and bool(act["bad_active"].all()) and bool(res.feasible.all())
    assert bool((res.kl_bad >= 0.9 * xi).all())
    assert bool((res.kl_prior <= 1.1 * eps).all())


def test_adaptive_rule_widens_after_gain_narrows_after_loss():
    st = BoundState(torch.full((5,), 0.7, dtype=F64), torch.full((5,), 1.4, dtype=F64),
                    last_cost=torch.tensor([10.0, 10.0, 10.0, float("nan"), 10.0], dtype=F64),
                    good_active=torch.tensor([True, True, False, True, True]),
                    bad_active=torch.tensor([True, False, True, True, True]))
    now = torch.tensor([8.0, 12.0, 8.0, 8.0, 10.0], dtype=F64)
    new = adapt_relative_bounds(st, now, factor=2.0)
    # good gaps 0.3: x2 (cheaper, active), /2 (dearer, active), kept (inactive), kept (nan), kept (equal)
    assert torch.allclose(new.chi_rel, torch.tensor([0.4, 0.85, 0.7, 0.7, 0.7], dtype=F64))
    # bad gaps 0.4: x2, kept (inactive), x2, kept (nan), kept (equal)
    assert torch.allclose(new.xi_rel, torch.tensor([1.8, 1.4, 1.8, 1.4, 1.4], dtype=F64))
    assert torch.equal(new.last_cost, now)
    # the gaps stay inside their limits
    wide = BoundState(torch.full((1,), 0.11, dtype=F64), torch.full((1,), 1.13, dtype=F64),
                      torch.tensor([1.0], dtype=F64), torch.tensor([True]), torch.tensor([True]))
    w = adapt_relative_bounds(wide, torch.tensor([0.5], dtype=F64), 2.0)
    assert float(w.chi_rel) == pytest.approx(0.1)  # gap capped at 0.9
    n = adapt_relative_bounds(wide, torch.tensor([2.0], dtype=F64), 2.0)
    assert float(n.xi_rel) == pytest.approx(1.0 + GAP_MIN_BAD)  # gap 0.065 floored
    narrow = adapt_relative_bounds(BoundState(torch.full((1,), 0.85, dtype=F64), torch.full((1,), 1.2, dtype=F64),
                                              torch.tensor([1.0], dtype=F64), torch.tensor([True]),
                                              torch.tensor([True])), torch.tensor([2.0], dtype=F64), 2.0)
    assert float(narrow.chi_rel) == pytest.approx(1.0 - GAP_MIN_GOOD)  # gap 0.075 floored
    # ... and the floors lie beyond the solver's tolerance: a floored bound still acts
    assert (1.0 - GAP_MIN_GOOD) * (1.0 + KL_TOL) < 1.0 < (1.0 + GAP_MIN_BAD) * (1.0 - KL_TOL)
    # the first call only records the cost
    first = adapt_relative_bounds(BoundState(torch.full((1,), 0.9, dtype=F64), torch.full((1,), 1.1, dtype=F64)),
                                  torch.tensor([3.0], dtype=F64), 2.0)
    assert float(first.chi_rel) == 0.9 and float(first.last_cost) == 3.0


def test_relative_bad_bound_within_the_tolerance_leaves_the_plain_step():
    """xi_rel = 1.05: the plain MDGPS step meets xi (1 - KL_TOL) already, so nu stays 0 and the
    update is the plain step, reported met (why the config refuses xi_rel <= XI_REL_MIN)."""
    dyn, cost, prior, _, bad = _problem()
    eps = 0.05 * kl_divergence(prior, bad, dyn)
    plain = dualist_update(dyn, cost, prior, eps=eps)
    _, xi = dualist_bounds("relative", T=30, chi=0.4, xi=60.0, reference=plain.policy, dynamics=dyn, good=None,
                           bad=bad, xi_rel=1.05)
    res = dualist_update(dyn, cost, prior, None, bad, eps=eps, xi=xi, max_nu=1e4, infeasible="cap")
    act = constraint_activity(res.kl_good, None, res.omega, res.kl_bad, xi, res.nu, 0.1, 1e4)
    assert bool((res.nu == 0).all()) and bool(act["bad_met"].all()) and not bool(act["bad_active"].any())
    assert bool((res.kl_bad < xi).all())  # below the bound itself, within its tolerance
    torch.testing.assert_close(res.policy.k, plain.policy.k, rtol=1e-6, atol=1e-9)


def test_a_tighter_tolerance_lets_the_same_mild_bad_bound_act():
    """The same xi_rel = 1.05 as above with kl_tol = 0.01: nu > 0, and the bound holds to that
    tolerance (the plain step does not meet it)."""
    tol = 0.01
    dyn, cost, prior, _, bad = _problem()
    eps = 0.05 * kl_divergence(prior, bad, dyn)
    plain = dualist_update(dyn, cost, prior, eps=eps, kl_tol=tol)
    _, xi = dualist_bounds("relative", T=30, chi=0.4, xi=60.0, reference=plain.policy, dynamics=dyn, good=None,
                           bad=bad, xi_rel=1.05)
    res = dualist_update(dyn, cost, prior, None, bad, eps=eps, xi=xi, max_nu=1e4, infeasible="cap", kl_tol=tol)
    act = constraint_activity(res.kl_good, None, res.omega, res.kl_bad, xi, res.nu, 0.1, 1e4, tol=tol)
    assert bool((res.nu > 0).all()) and bool(act["bad_active"].all()) and bool(act["bad_met"].all())
    assert bool((res.kl_bad >= (1 - tol) * xi).all())
    assert not bool((kl_divergence(plain.policy, bad, dyn) >= (1 - tol) * xi).any())  # the plain step fails it


def test_the_tolerance_sets_the_refused_band_and_the_adaptive_floors():
    small_config("algo=dmdgps", "bounds=relative", "algo.kl_tol=0.02", "algo.chi_rel=0.95", "algo.xi_rel=1.05")
    with pytest.raises(ConfigError, match="algo.xi_rel = 1.01.*kl_tol = 0.02.*never acts"):
        small_config("algo=bmdgps", "bounds=relative", "algo.kl_tol=0.02", "algo.xi_rel=1.01")
    with pytest.raises(ConfigError, match="algo.kl_tol"):
        small_config("algo.kl_tol=0.0")
    for tol in (0.02, 0.1, 0.3):
        floor_good, floor_bad = gap_floors(tol)
        assert (1.0 - floor_good) * (1.0 + tol) < 1.0 < (1.0 + floor_bad) * (1.0 - tol)
    st = BoundState(torch.full((1,), 0.97, dtype=F64), torch.full((1,), 1.03, dtype=F64),
                    torch.tensor([1.0], dtype=F64), torch.tensor([True]), torch.tensor([True]))
    worse = torch.tensor([2.0], dtype=F64)
    # at the default tolerance the narrowed gaps are floored beyond 0.1, at 0.02 they may stay small
    assert float(adapt_relative_bounds(st, worse, 1.5).xi_rel) == pytest.approx(1.0 + GAP_MIN_BAD)
    assert float(adapt_relative_bounds(st, worse, 1.5, tol=0.02).xi_rel) == pytest.approx(1.0 + gap_floors(0.02)[1])


@pytest.mark.parametrize("algo,field,value", [("dmdgps", "chi_rel", 0.95), ("dmdgps", "xi_rel", 1.05),
                                              ("bmdgps", "xi_rel", 1.1)])
@pytest.mark.parametrize("bounds", ["relative", "adaptive"])
def test_relative_factors_within_the_tolerance_are_refused(algo, field, value, bounds):
    with pytest.raises(ConfigError, match=f"algo.{field} = {value}.*never acts"):
        small_config(f"algo={algo}", f"bounds={bounds}", f"algo.{field}={value}")
    small_config("algo=bmdgps", f"bounds={bounds}", "algo.chi_rel=0.95")  # B-MDGPS has no good constraint


def test_activity_flags():
    kl_good = torch.tensor([1.0, 5.0, 5.0], dtype=F64)
    chi = torch.tensor([2.0, 2.0, 2.0], dtype=F64)
    omega = torch.tensor([0.0, 0.1, 0.05], dtype=F64)
    kl_bad = torch.tensor([10.0, 1.0, 1.0], dtype=F64)
    xi = torch.tensor([5.0, 5.0, 5.0], dtype=F64)
    nu = torch.tensor([0.0, 2.0, 1.0], dtype=F64)
    a = constraint_activity(kl_good, chi, omega, kl_bad, xi, nu, max_omega=0.1, max_nu=2.0)
    assert a["good_active"].tolist() == [False, True, True]
    assert a["good_met"].tolist() == [True, False, False]
    assert a["good_capped"].tolist() == [False, True, False]
    assert a["bad_met"].tolist() == [True, False, False]
    assert a["bad_capped"].tolist() == [False, True, False]
    none = constraint_activity(kl_good, None, omega, kl_bad, None, nu, 0.1, 2.0)
    assert not any(bool(v.any()) for v in none.values())


@pytest.mark.parametrize("field,value", [("chi_rel", 1.5), ("chi_rel", 0.0), ("xi_rel", 0.5),
                                         ("adapt_factor", 1.0), ("dualist_bounds", "loose"),
                                         ("good_bad_model", "wide")])
def test_bad_bound_settings_are_refused_by_name(field, value):
    with pytest.raises(ConfigError, match=f"algo.{field}"):
        small_config(f"algo.{field}={value}")


def _metrics(path):
    with open(path / "metrics.csv") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.parametrize("scheme", ["relative", "adaptive"])
def test_loop_relative_bounds_act_and_are_recorded(tmp_path, scheme):
    """B-MDGPS with relative bounds: nu > 0 in its updates, the bound is finite and positive in
    metrics.csv and the activity fractions are written; bounds=authors gives the fixed xi T."""
    cfg = small_config("algo=bmdgps", f"algo.dualist_bounds={scheme}", "algo.xi_rel=2.0", "algo.max_nu=1e6",
                       "algo.good_bad_model=local", "iterations=3", "record=false", "figures=false")
    run(cfg, tmp_path / scheme)
    rows = _metrics(tmp_path / scheme)
    assert all(float(r["bad_active_frac"]) > 0 for r in rows)
    assert all(0.0 <= float(r[f"bad_{w}_frac"]) <= 1.0 for r in rows for w in ("active", "met", "capped"))
    assert all(float(r["xi_c0"]) > 0 and math.isfinite(float(r["xi_c0"])) for r in rows)
    assert "good_active_frac" not in rows[0] and "chi_c0" not in rows[0]  # B-MDGPS has no good constraint
    fixed = small_config("algo=bmdgps", "bounds=authors", "iterations=3", "record=false", "figures=false")
    run(fixed, tmp_path / "fixed")
    assert all(float(r["xi_c0"]) == 60.0 * fixed.horizon for r in _metrics(tmp_path / "fixed"))


def test_adaptive_state_survives_resume(tmp_path):
    """The adaptive factors are checkpointed: 2 + 1 resumed iterations equal 3 straight ones."""
    over = ("algo=dmdgps", "algo.dualist_bounds=adaptive", "algo.good_bad_model=local", "algo.max_omega=1e6",
            "record=false", "figures=false")
    run(small_config(*over, "iterations=3"), tmp_path / "straight")
    run(small_config(*over, "iterations=2"), tmp_path / "resumed")
    run(small_config(*over, "iterations=3"), tmp_path / "resumed")  # continues from its checkpoint
    a, b = _metrics(tmp_path / "straight"), _metrics(tmp_path / "resumed")
    strip = lambda rows: [{k: v for k, v in r.items() if not k.startswith("seconds")} for r in rows]  # noqa: E731
    assert strip(a) == strip(b)


def test_recentred_local_passes_through_the_sample_and_keeps_the_gains():
    from dgps.algo.good_bad import recentred_local
    from dgps.task.sampling import SampleBatch

    dyn, _, prior, _, _ = random_problem(M=2, T=15, dX=4, dU=2, seed=4)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, 15, 4, generator=g, dtype=F64)
    u = torch.randn(2, 3, 15, 2, generator=g, dtype=F64)
    samples = SampleBatch(x, u, torch.zeros(2, 3, 15, dtype=F64))
    idx = torch.tensor([[1], [2]])
    q = recentred_local(samples, idx, prior)
    assert torch.equal(q.K, prior.K) and torch.equal(q.cov, prior.cov)
    for m, n in ((0, 1), (1, 2)):  # the mean action at the sample's states is its action
        mean = (q.K[m] @ x[m, n].unsqueeze(-1)).squeeze(-1) + q.k[m]
        assert torch.allclose(mean, u[m, n], atol=1e-12)
    # KL(p_i || q) has no covariance or gain part: 0.5 sum_t d' C^-1 d with d = k_p - k_q
    d = prior.k - q.k
    expect = 0.5 * (d.unsqueeze(-2) @ torch.linalg.inv(prior.cov) @ d.unsqueeze(-1)).sum((-1, -2, -3))
    assert torch.allclose(kl_divergence(prior, q, dyn), expect, rtol=1e-10)
    parts = constraint_scales(prior, q, dyn)
    assert torch.allclose(parts["covariance"], torch.zeros(2, dtype=F64), atol=1e-10)
    assert torch.allclose(parts["feedback"], torch.zeros(2, dtype=F64), atol=1e-10)


def test_bounds_groups_and_the_paper_preset():
    rel = small_config("bounds=relative").algo
    assert (rel.dualist_bounds, rel.good_bad_model, rel.max_omega, rel.max_nu) == ("relative", "local", 1e4, 1e4)
    for over in (["bounds=authors"], ["preset=paper"], ["bounds=adaptive", "preset=paper"],
                 ["bounds=mild", "preset=paper"]):
        a = small_config(*over).algo
        assert (a.dualist_bounds, a.good_bad_model, a.good_bad_cov, a.chi, a.xi, a.max_omega, a.max_nu) == \
            ("fixed", "open_loop", 0.03, 0.4, 60.0, 0.1, 2.0), over
        assert a.kl_tol == 0.1, over
    default = small_config().algo  # bounds=mild
    assert (default.dualist_bounds, default.good_bad_model, default.chi_rel, default.xi_rel, default.kl_tol) == \
        ("relative", "local", 0.95, 1.05, 0.02)
    assert small_config("bounds=adaptive").algo.dualist_bounds == "adaptive"


def test_dualist_scales_command(capsys):
    """`python -m dgps.tools.dualist_scales`: the authors' open-loop KLs carry the closed-form covariance
    floor of section 3.10; the re-centred ones have none, and no feedback part."""
    from dgps.tools.dualist_scales import main

    assert main(["horizon=30", "samples=3", "task.policy.iterations=10"]) == 0
    out = capsys.readouterr().out
    # the labels hold "||": the four numbers are the last cells
    rows = [line.strip().strip("|").split("|")[-4:] for line in out.splitlines() if line.startswith("| KL(")]
    assert len(rows) == 4
    cov = [float(r[0]) for r in rows]
    s, c = 0.5, 0.03  # planar3's initial variance against the authors' covariance
    assert cov[0] == pytest.approx(0.5 * 30 * 3 * (s / c - 1 - math.log(s / c)), rel=1e-3)
    assert abs(cov[2]) < 1e-6 and abs(cov[3]) < 1e-6
    assert all(abs(float(r[2])) < 1e-6 for r in rows[2:])  # no feedback part
    assert "chi T = 12" in out and "xi T = 1800" in out


# ---------------------------------------------------------------------------------------------
# authors_scaled: the final clip of xi's multiplier, the first iteration's fixed bounds
# ---------------------------------------------------------------------------------------------
def test_authors_scaled_xi_multiplier_is_clipped_twice():
    """xi T clip(clip(J(b) / J(p), 0.1, 10), 0.1, 3) (the authors' min/max_bad_rel_diff, then
    min/max_bad_mult): ratios 50 -> 10 -> 3, 5 -> 3, 2 -> 2, 0.5 -> 0.5, 0.01 -> 0.1 -> 0.1; without
    the second clip 50 gives 10. chi T clip(5 step_mult, 0.1, 10) is unchanged."""
    from dgps.algo.dualist_bounds import adapted_dualist_bounds

    t = lambda *v: torch.tensor(v, dtype=F64)  # noqa: E731
    cur = t(1.0, 2.0, 4.0, 10.0, 100.0)
    bad = t(50.0, 10.0, 8.0, 5.0, 1.0)
    mult = [3.0, 3.0, 2.0, 0.5, 0.1]
    chi, xi = adapted_dualist_bounds(t(*[200.0] * 5), t(*[3e4] * 5), t(1.0, 0.5, 3.0, 0.01, 1.0), bad, cur,
                                     bad_mult=(0.1, 3.0))
    assert xi.tolist() == pytest.approx([3e4 * m for m in mult], rel=1e-12)
    assert chi.tolist() == pytest.approx([1000.0, 500.0, 2000.0, 20.0, 1000.0], rel=1e-12)
    _, xi1 = adapted_dualist_bounds(t(200.0), t(3e4), t(1.0), t(50.0), t(1.0))
    assert xi1.tolist() == [3e5]  # the first clip alone
    _, xi2 = adapted_dualist_bounds(t(200.0), t(3e4), t(1.0), t(50.0), t(1.0), bad_mult=(0.1, 2.0))
    assert xi2.tolist() == [6e4]  # the configured range


def test_authors_scaled_keeps_the_fixed_bounds_without_costs():
    """dualist_bounds("authors_scaled") without the costs (the first iteration) is the fixed scheme;
    with them, the rescaled bounds with the configured second clip."""
    dyn, _, prior, good, bad = random_problem(M=2, T=25, seed=0)
    t = lambda *v: torch.tensor(v, dtype=F64)  # noqa: E731
    kw = dict(T=25, chi=0.4, xi=60.0, reference=prior, dynamics=dyn, good=good, bad=bad, step_mult=t(2.0, 0.5))
    chi, xi = dualist_bounds("authors_scaled", **kw)
    assert chi.tolist() == [10.0, 10.0] and xi.tolist() == [1500.0, 1500.0]
    chi, xi = dualist_bounds("authors_scaled", cost_bad=t(40.0, 1.0), cost_current=t(1.0, 1.0),
                             bad_mult=(0.1, 3.0), **kw)
    assert chi.tolist() == pytest.approx([100.0, 25.0]) and xi.tolist() == pytest.approx([4500.0, 1500.0])


def test_loop_authors_scaled_first_iteration_is_fixed_then_rescaled(tmp_path):
    """In the loop, bounds=authors_scaled: iteration 0 has chi T and xi T (the authors' multipliers
    1), later ones chi T clip(5 step_mult, 0.1, 10) and xi within [0.1, 3] xi T."""
    cfg = small_config("algo=dmdgps", "bounds=authors_scaled", "iterations=3", "record=false", "figures=false")
    assert (cfg.algo.dualist_bounds, cfg.algo.min_bad_mult, cfg.algo.max_bad_mult, cfg.algo.max_nu,
            cfg.algo.max_omega, cfg.algo.good_bad_cov, cfg.algo.kl_tol) == ("authors_scaled", 0.1, 3.0, 2.0, 0.1,
                                                                             0.03, 0.1)
    run(cfg, tmp_path / "scaled")
    rows = _metrics(tmp_path / "scaled")
    T, M = cfg.horizon, len(cfg.task.train)
    for i in range(M):
        assert float(rows[0][f"chi_c{i}"]) == 0.4 * T and float(rows[0][f"xi_c{i}"]) == 60.0 * T
    for r in rows[1:]:
        for i in range(M):
            sm = float(r[f"step_mult_c{i}"])
            assert float(r[f"chi_c{i}"]) == pytest.approx(0.4 * T * min(max(5 * sm, 0.1), 10.0), rel=1e-12)
            assert 0.1 * 60.0 * T * (1 - 1e-12) <= float(r[f"xi_c{i}"]) <= 3.0 * 60.0 * T * (1 + 1e-12)
    assert "b_safe_share" in rows[0] and "per_axis_hinge_total" in rows[0]  # bounds=authors_scaled's metrics


@pytest.mark.parametrize("override,field", [("algo.min_bad_mult=0", "algo.min_bad_mult"),
                                            ("algo.max_bad_mult=0.05", "algo.max_bad_mult"),
                                            ("algo.multiplier_order=swapped", "algo.multiplier_order"),
                                            ("algo.rank_by=risk", "algo.rank_by"),
                                            ("algo.dual_solver=adam", "algo.dual_solver"),
                                            ("algo.dual_search=bfgs", "algo.dual_search")])
def test_bad_authors_options_are_refused_by_name(override, field):
    with pytest.raises(ConfigError, match=f"^config error: {field} = "):
        small_config(override)
    with pytest.raises(ConfigError, match="^config error: algo.dual_solver = 'reference': needs algo.dual_fallback=cap"):
        small_config("algo.dual_solver=reference", "algo.dual_fallback=relax")
