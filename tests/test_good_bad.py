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
