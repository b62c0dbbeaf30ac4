"""Good/bad selection and fitting (dgps.algo.good_bad)."""
import pytest
import torch

from dgps.algo.good_bad import drop_worst_mask, fit_trajectory_distribution, rank_samples, select_good_bad
from dgps.task.sampling import SampleBatch

DT = torch.float64


def _cost_from_totals(totals):
    """[M, N] totals -> [M, N, T=2] per-step costs with those sums."""
    t = torch.as_tensor(totals, dtype=DT)
    return torch.stack([0.25 * t, 0.75 * t], -1)


def test_selection_picks_lowest_and_highest():
    cost = _cost_from_totals([[5.0, 1.0, 9.0, 3.0, 7.0], [2.0, 8.0, 4.0, 6.0, 0.0]])
    g, b = select_good_bad(cost, 2, 2)
    assert g.tolist() == [[1, 3], [4, 0]]
    assert b.tolist() == [[2, 4], [1, 3]]


def test_ties_break_by_sample_index_deterministically():
    cost = _cost_from_totals([[1.0, 1.0, 1.0, 1.0]])
    for _ in range(3):
        g, b = select_good_bad(cost, 1, 2)
        assert g.tolist() == [[0]] and b.tolist() == [[3, 2]]
    cost = _cost_from_totals([[2.0, 1.0, 2.0, 1.0, 3.0]])
    g, b = select_good_bad(cost, 2, 2)
    assert g.tolist() == [[1, 3]] and b.tolist() == [[4, 2]]


def test_invalid_and_nonfinite_samples_are_excluded():
    cost = _cost_from_totals([[0.0, 5.0, 1.0, 9.0, 2.0]])
    cost[0, 4, 0] = float("nan")
    valid = torch.tensor([[False, True, True, True, True]])
    g, b, ok = select_good_bad(cost, 1, 1, valid, return_ok=True)
    assert g.tolist() == [[2]] and b.tolist() == [[3]] and ok.tolist() == [True]
    order, n = rank_samples(cost, valid)
    assert order[0, :3].tolist() == [2, 1, 3] and n.tolist() == [3]
    _, _, ok = select_good_bad(cost, 2, 2, valid, return_ok=True)
    assert ok.tolist() == [False]  # 3 usable samples cannot give 2 good + 2 bad


def test_too_many_requested_raises():
    with pytest.raises(ValueError, match="n_good, n_bad"):
        select_good_bad(torch.zeros(2, 3, 4), 2, 2)


def test_drop_worst_mask():
    cost = _cost_from_totals([[5.0, 1.0, 9.0, 3.0], [1.0, 1.0, 1.0, 1.0]])
    keep = drop_worst_mask(cost, 2)
    assert keep.tolist() == [[False, True, False, True], [True, True, False, False]]
    with pytest.raises(ValueError, match="drop_worst_k"):
        drop_worst_mask(cost, 4)


def _linear_samples(M=2, N=8, T=3, dX=3, dU=2, noise=0.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    K = torch.randn(M, T, dU, dX, generator=g, dtype=DT)
    k = torch.randn(M, T, dU, generator=g, dtype=DT)
    x = torch.randn(M, N, T, dX, generator=g, dtype=DT)
    eps = torch.randn(M, N, T, dU, generator=g, dtype=DT)
    u = torch.einsum("mtij,mntj->mnti", K, x) + k[:, None] + noise * eps
    cost = torch.arange(M * N * T, dtype=DT).reshape(M, N, T)
    return SampleBatch(x, u, cost), K, k


def test_single_sample_is_open_loop_with_fixed_cov():
    s, *_ = _linear_samples()
    g, b = select_good_bad(s.cost, 1, 1)
    assert g.tolist() == [[0], [0]] and b.tolist() == [[7], [7]]
    pg = fit_trajectory_distribution(s, g)
    assert torch.equal(pg.K, torch.zeros_like(pg.K))
    assert torch.allclose(pg.k, s.u[:, 0])
    assert torch.allclose(pg.cov, 0.03 * torch.eye(2, dtype=DT).expand(2, 3, 2, 2))
    pb = fit_trajectory_distribution(s, b, cov=0.5)
    assert torch.allclose(pb.k, s.u[:, 7]) and torch.allclose(pb.cov[0, 0], 0.5 * torch.eye(2, dtype=DT))


def test_several_samples_regression_recovers_linear_controller():
    s, K, k = _linear_samples(N=8)
    idx = torch.tensor([[0, 1, 2, 3, 4, 5], [7, 6, 5, 4, 3, 2]])
    p = fit_trajectory_distribution(s, idx, prior_strength=0.0)
    assert torch.allclose(p.K, K, atol=1e-7) and torch.allclose(p.k, k, atol=1e-7)


def test_floor_mode_keeps_fitted_cov_above_floor():
    s, *_ = _linear_samples(N=40, noise=0.5, seed=1)
    idx = torch.arange(40).expand(2, 40)
    p = fit_trajectory_distribution(s, idx, cov=0.03, cov_mode="floor", prior_strength=0.0)
    ev = torch.linalg.eigvalsh(p.cov)
    assert (ev >= 0.03 - 1e-12).all()
    # the residual variance of noise 0.5 (0.25, less the dX + 1 fitted dofs) stays well above the floor
    assert ((ev > 0.1) & (ev < 0.4)).all()
    tight = fit_trajectory_distribution(s, idx, cov=1.0, cov_mode="floor")
    assert torch.allclose(torch.linalg.eigvalsh(tight.cov), torch.ones(2, 3, 2, dtype=DT))


# ---------------------------------------------------------------------------------------------
# algo.rank_by: which samples are g and b (dgps.algo.good_bad.ranking_cost, fit_variant)
# ---------------------------------------------------------------------------------------------
def _planar_cost():
    from dgps.config import compose
    from dgps.task.cost import ReachingCost, StateLayout

    return ReachingCost(compose(["task=planar3"]).task.cost, StateLayout(3, True), 0.05, 0.4), StateLayout(3, True)


def _unsafe_batch():
    """Two conditions of four samples, T = 5, hand-built: in condition 0 sample 2 passes through the
    obstacle (o = ee - obstacle = (0.02, 0) at t = 1..3, inside its 0.05 m radius) and sample 3 is
    the costliest, far from it; in condition 1 no sample comes near (safe cost 0 for all)."""
    cost_model, lay = _planar_cost()
    M, N, T = 2, 4, 5
    x = torch.zeros(M, N, T, lay.dX, dtype=DT)
    o = lay.o_pos_slice
    x[..., o.start] = 1.0  # 1 m from the obstacle: no hinge
    x[0, 2, 1:4, o.start] = 0.02
    x[0, 1, 2, o.start] = 0.12  # inside d_safe (0.15 from the surface) once, not touching: a little unsafe
    totals = torch.tensor([[10.0, 20.0, 15.0, 90.0], [40.0, 10.0, 30.0, 20.0]], dtype=DT)
    cost = (totals / T)[..., None].expand(M, N, T).clone()
    return cost_model, SampleBatch(x, torch.zeros(M, N, T, 3, dtype=DT), cost)


def test_rank_by_safety_makes_the_unsafe_sample_b_and_cost_the_costliest():
    from dgps.algo.good_bad import ranking_cost, sample_safe_cost

    cost_model, s = _unsafe_batch()
    safe = sample_safe_cost(cost_model, s.x)
    # by hand: sample 2 is 0.03 m inside the surface for 3 steps: max(0.15 - (-0.03), 0) = 0.18 each, weight
    # w6 = 2e3 (no step is the last): 3 * 0.18 * 2e3; sample 1: 0.15 - 0.07 = 0.08 once
    assert safe[0].tolist() == pytest.approx([0.0, 0.08 * 2e3, 3 * 0.18 * 2e3, 0.0], rel=1e-9, abs=1e-9)
    assert safe[1].tolist() == [0.0] * 4
    _, b_cost = select_good_bad(ranking_cost(s, cost_model, "cost"), 1, 1, s.usable())
    g_safe, b_safe = select_good_bad(ranking_cost(s, cost_model, "safety"), 1, 1, s.usable())
    assert b_cost[:, 0].tolist() == [3, 0]  # the costliest
    assert b_safe[0, 0] == 2 and g_safe[0, 0] == 0  # the unsafe one; g: the first of the safe ones
    # condition 1 has no safe cost at all: ranked by the total cost (the authors' fallback)
    assert b_safe[1, 0] == 0 and g_safe[1, 0] == 1
    assert torch.equal(ranking_cost(s, cost_model, "cost"), s.cost)
    with pytest.raises(ValueError, match="algo.rank_by"):
        ranking_cost(s, cost_model, "risk")


def test_fallback_counts_only_usable_samples():
    """A condition whose only unsafe sample is unusable has no safe cost among its usable ones: total."""
    from dgps.algo.good_bad import ranking_cost

    cost_model, s = _unsafe_batch()
    valid = torch.ones(2, 4, dtype=torch.bool)
    valid[0, 1] = valid[0, 2] = False
    s = SampleBatch(s.x, s.u, s.cost, valid)
    _, b = select_good_bad(ranking_cost(s, cost_model, "safety"), 1, 1, s.usable())
    assert b[0, 0] == 3


def test_fit_variant_fits_what_the_variant_and_the_multiplier_order_need():
    from types import SimpleNamespace

    from dgps.algo.good_bad import fit_variant

    cost_model, s = _unsafe_batch()
    s = SampleBatch(s.x, torch.randn(2, 4, 5, 3, dtype=DT, generator=torch.Generator().manual_seed(0)), s.cost)
    base = dict(n_good=1, n_bad=1, good_bad_model="open_loop", good_bad_cov=0.03, rank_by="safety")
    for (use_good, use_bad, order), want in {
            (True, True, "paper"): (True, True, False, False), (False, True, "paper"): (False, True, False, False),
            (False, True, "authors"): (False, True, True, False), (True, False, "authors"): (True, False, False, True),
            (True, True, "authors"): (True, True, False, False)}.items():
        a = SimpleNamespace(use_good=use_good, use_bad=use_bad, multiplier_order=order, **base)
        good, bad, gi, bi, cg, cb = fit_variant(s, cost_model, a, None)
        assert tuple(v is not None for v in (good, bad, cg, cb)) == want, (use_good, use_bad, order)
        assert bi[0, 0] == 2 and gi[0, 0] == 0
        for q, idx in ((good, gi), (cg, gi), (bad, bi), (cb, bi)):  # open loop: k = the sample's actions
            if q is not None:
                assert torch.equal(q.k[0], s.u[0, idx[0, 0]]) and bool((q.K == 0).all())
