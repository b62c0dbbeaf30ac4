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
