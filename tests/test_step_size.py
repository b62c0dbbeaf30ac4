import torch

from dgps.algo.dualist_bounds import adapted_dualist_bounds
from dgps.algo.step_size import update_step_mult


def t(*v):
    return torch.tensor(v, dtype=torch.float64)


def test_step_rule_matches_formula_and_clips():
    mult = t(1.0, 1.0, 1.0, 2.9)
    prev_pbar = t(100.0, 100.0, 100.0, 100.0)
    prev_new = t(90.0, 90.0, 90.0, 90.0)  # predicted improvement 10
    # actual improvement: 10 (as predicted), 5 (half), -20 (got worse), 10
    cur_pbar = t(90.0, 95.0, 120.0, 90.0)
    new, pred, act = update_step_mult(mult, prev_pbar, prev_new, cur_pbar, 0.5, 3.0)
    assert torch.allclose(pred, t(10, 10, 10, 10)) and torch.allclose(act, t(10, 5, -20, 10))
    # predicted - actual = 0 -> 10/(2e-4) clipped to 5 -> mult 5 clipped to 3
    # = 5 -> 10/10 = 1 -> mult 1
    # = 30 -> 10/60 = 1/6 -> mult 1/6 clipped to 0.5
    # 2.9 * 5 clipped to 3
    assert torch.allclose(new, t(3.0, 1.0, 0.5, 3.0))


def test_step_rule_keeps_previous_on_nonfinite():
    new, _, _ = update_step_mult(t(1.5), t(float("nan")), t(1.0), t(1.0))
    assert torch.equal(new, t(1.5))


def test_adapted_bounds():
    chi, xi = adapted_dualist_bounds(t(200.0), t(30000.0), t(1.0, 0.01), t(50.0, 1e9), t(100.0, 1.0))
    assert torch.allclose(chi, t(1000.0, 20.0))
    assert torch.allclose(xi, t(15000.0, 300000.0))
