import math

import pytest
import torch

from dgps.task.noise import exploration_noise, noise_seed, smooth_noise


def test_noise_depends_only_on_indices():
    a = exploration_noise(seed=3, iteration=2, conditions=[0, 1, 2, 3], n_samples=4, horizon=50, dU=3)
    b = exploration_noise(seed=3, iteration=2, conditions=[2], n_samples=4, horizon=50, dU=3)
    assert torch.equal(a[2], b[0])  # same condition index -> same noise, whatever else is asked for
    c = exploration_noise(seed=3, iteration=3, conditions=[2], n_samples=4, horizon=50, dU=3)
    assert not torch.allclose(b, c)
    d = exploration_noise(seed=4, iteration=2, conditions=[2], n_samples=4, horizon=50, dU=3)
    assert not torch.allclose(b, d)


def test_seeds_distinct():
    seeds = {noise_seed(s, i, c, j) for s in range(3) for i in range(5) for c in range(4) for j in range(6)}
    assert len(seeds) == 3 * 5 * 4 * 6


def test_smoothing_unit_variance_and_correlated():
    g = torch.Generator().manual_seed(0)
    w = torch.randn(200, 400, 2, generator=g, dtype=torch.float64)
    s = smooth_noise(w, sigma=2.0)
    assert torch.allclose(s.std(dim=-2), torch.ones(200, 2, dtype=torch.float64), atol=1e-9)
    # lag-1 autocorrelation of smoothed noise is high, of white noise about zero
    def lag1(x):
        x = x - x.mean(dim=-2, keepdim=True)
        return ((x[:, 1:] * x[:, :-1]).mean() / (x * x).mean()).item()
    assert abs(lag1(w)) < 0.02
    assert lag1(s) > 0.8


def test_short_horizon_and_no_smoothing():
    n = exploration_noise(0, 0, [0], 2, 3, 2, smooth_sigma=2.0)
    assert n.shape == (1, 2, 3, 2) and torch.isfinite(n).all()
    raw = exploration_noise(0, 0, [0], 1, 10, 1, smooth_sigma=0.0)
    g = torch.Generator().manual_seed(noise_seed(0, 0, 0, 0))
    assert torch.equal(raw[0, 0], torch.randn(10, 1, generator=g, dtype=torch.float64))


def _old_exploration_noise(seed, iteration, conditions, n_samples, horizon, dU, smooth_sigma):
    """The noise as it was drawn before task.noise_var_scale existed (an independent re-derivation)."""
    out = torch.empty(len(conditions), n_samples, horizon, dU, dtype=torch.float64)
    for a, c in enumerate(conditions):
        for j in range(n_samples):
            g = torch.Generator().manual_seed(noise_seed(seed, iteration, c, j))
            out[a, j] = torch.randn(horizon, dU, generator=g, dtype=torch.float64)
    return smooth_noise(out, smooth_sigma)


@pytest.mark.parametrize("sigma", [2.0, 0.0])
def test_default_scale_is_bitwise_the_old_noise(sigma):
    ref = _old_exploration_noise(5, 3, [1, 3], 4, 60, 3, sigma)
    got = exploration_noise(5, 3, [1, 3], 4, 60, 3, smooth_sigma=sigma)
    assert torch.equal(got, ref)
    assert torch.equal(exploration_noise(5, 3, [1, 3], 4, 60, 3, smooth_sigma=sigma, var_scale=1.0,
                                         renormalize=False), ref)
    # a scale without renormalizing multiplies the old noise by sqrt(scale)
    scaled = exploration_noise(5, 3, [1, 3], 4, 60, 3, smooth_sigma=sigma, var_scale=0.1)
    assert torch.equal(scaled, ref * math.sqrt(0.1))


@pytest.mark.parametrize("sigma, scale", [(5.0, 0.1), (2.0, 3.0), (0.0, 0.1), (5.0, 1.0)])
def test_renormalized_noise_has_the_scale_as_empirical_variance_per_trajectory(sigma, scale):
    n = exploration_noise(0, 1, [0, 1, 2, 3], 6, 60, 3, smooth_sigma=sigma, var_scale=scale, renormalize=True)
    assert n.shape == (4, 6, 60, 3) and n.dtype == torch.float64
    # population variance over time (numpy's var, ddof 0), per condition, sample and dimension
    var = ((n - n.mean(dim=2, keepdim=True)) ** 2).mean(dim=2)
    assert torch.allclose(var, torch.full_like(var, scale), rtol=0, atol=1e-12)
    # it is the smoothed (not renormalized) noise rescaled, trajectory by trajectory
    raw = exploration_noise(0, 1, [0, 1, 2, 3], 6, 60, 3, smooth_sigma=0.0)
    smooth = smooth_noise(raw, sigma, renormalize=False)
    ratio = n / smooth
    assert torch.allclose(ratio, ratio[:, :, :1].expand_as(ratio), rtol=1e-12, atol=0)
    if sigma > 0:  # the old ddof-1 unit renormalization leaves population variance (T - 1) / T
        old = exploration_noise(0, 1, [0, 1, 2, 3], 6, 60, 3, smooth_sigma=sigma)
        assert torch.allclose(n, old * math.sqrt(scale * 60 / 59), rtol=1e-12, atol=1e-14)


def test_renormalized_noise_depends_only_on_the_indices():
    kw = dict(n_samples=5, horizon=40, dU=3, smooth_sigma=5.0, var_scale=0.1, renormalize=True)
    a = exploration_noise(seed=3, iteration=2, conditions=[0, 1, 2, 3], **kw)
    torch.manual_seed(123)  # the global generator (the algorithm's sampling state) plays no part
    torch.rand(17)
    b = exploration_noise(seed=3, iteration=2, conditions=[2], **kw)
    assert torch.equal(a[2], b[0])
    fewer = exploration_noise(seed=3, iteration=2, conditions=[2], **{**kw, "n_samples": 2})
    assert torch.equal(fewer[0], a[2, :2])  # a sample's noise does not depend on how many are drawn
    assert not torch.allclose(exploration_noise(seed=3, iteration=3, conditions=[2], **kw), b)
    assert not torch.allclose(exploration_noise(seed=4, iteration=2, conditions=[2], **kw), b)


def test_bad_scale_and_too_short_horizon_are_refused():
    with pytest.raises(ValueError, match="var_scale"):
        exploration_noise(0, 0, [0], 1, 10, 1, var_scale=0.0)
    with pytest.raises(ValueError, match="T >= 2"):
        exploration_noise(0, 0, [0], 1, 1, 1, var_scale=0.1, renormalize=True)
