"""KL divergence, forward pass and expected cost against Monte-Carlo trajectories."""
import math

import torch

from dgps.lqg import (LinearGaussianPolicy, expected_cost, forward_pass, kl_divergence,
                      kl_divergence_per_t, policy_log_density_quadratic)
from tests.lqg_problems import random_problem



def _log_density(pol, t, x, u):
    """log N(u; K x + k, C) for samples x [M, N, dX], u [M, N, dU] (direct formula)."""
    mean = (pol.K[:, t, None] @ x.unsqueeze(-1)).squeeze(-1) + pol.k[:, t, None]
    d = u - mean
    maha = (d.unsqueeze(-2) @ pol.inv_cov[:, t, None] @ d.unsqueeze(-1)).squeeze((-2, -1))
    return -0.5 * (maha + pol.logdet[:, t, None] + pol.dU * math.log(2 * math.pi))


def _sample(pol, dyn, N, gen):
    """Trajectories of p through the dynamics: x [M, N, T, dX], u [M, N, T, dU]."""
    M, T, dX, dU = dyn.M, dyn.T, dyn.dX, dyn.dU
    x = dyn.x0_mean[:, None] + (torch.linalg.cholesky(dyn.x0_cov)[:, None] @ torch.randn(
        M, N, dX, 1, generator=gen, dtype=torch.float64)).squeeze(-1)
    Wc = torch.linalg.cholesky(dyn.cov)
    xs, us = [], []
    for t in range(T):
        u = (pol.K[:, t, None] @ x.unsqueeze(-1)).squeeze(-1) + pol.k[:, t, None] + (
            pol.chol[:, t, None] @ torch.randn(M, N, dU, 1, generator=gen,
                                               dtype=torch.float64)).squeeze(-1)
        xs.append(x)
        us.append(u)
        z = torch.cat([x, u], -1)
        x = (dyn.F[:, t, None] @ z.unsqueeze(-1)).squeeze(-1) + dyn.f[:, t, None] + (
            Wc[:, t, None] @ torch.randn(M, N, dX, 1, generator=gen,
                                         dtype=torch.float64)).squeeze(-1)
    return torch.stack(xs, 2), torch.stack(us, 2)


def test_kl_matches_monte_carlo():
    dyn, _, p, q, _ = random_problem(M=3, T=8, dX=3, dU=2, seed=11, good_shift=0.3)
    gen = torch.Generator().manual_seed(0)
    N = 20000
    x, u = _sample(p, dyn, N, gen)
    ratio = sum(_log_density(p, t, x[:, :, t], u[:, :, t]) - _log_density(q, t, x[:, :, t],
                                                                          u[:, :, t])
                for t in range(dyn.T))  # [M, N]
    mc, se = ratio.mean(1), ratio.std(1) / N**0.5
    kl = kl_divergence(p, q, dyn)
    assert bool(((kl - mc).abs() <= 4 * se).all()), (kl, mc, se)
    assert bool((kl > 10 * se).all())  # the test has power: the KL is far from 0


def test_expected_cost_and_marginals_match_monte_carlo():
    dyn, cost, p, *_ = random_problem(M=2, T=6, dX=3, dU=2, seed=12)
    gen = torch.Generator().manual_seed(1)
    N = 20000
    x, u = _sample(p, dyn, N, gen)
    z = torch.cat([x, u], -1)  # [M, N, T, dZ]
    c = (0.5 * (z.unsqueeze(-2) @ cost.L[:, None] @ z.unsqueeze(-1)).squeeze((-2, -1))
         + (cost.l[:, None] * z).sum(-1) + cost.c[:, None]).sum(-1)  # [M, N]
    mu, sigma = forward_pass(p, dyn)
    total, per_t = expected_cost(mu, sigma, cost)
    assert per_t.shape == (2, 6)
    assert bool(((total - c.mean(1)).abs() <= 4 * c.std(1) / N**0.5).all())
    zm = z.mean(1)
    zs = z.std(1)
    assert bool(((mu - zm).abs() <= 4 * zs / N**0.5).all())
    emp = torch.einsum("mnti,mntj->mtij", z - zm[:, None], z - zm[:, None]) / (N - 1)
    torch.testing.assert_close(sigma, emp, rtol=0.1, atol=0.05)


def test_kl_zero_for_identical_and_nonnegative_random():
    dyn, _, p, *_ = random_problem(M=2, T=10, dX=4, dU=2, seed=13)
    assert kl_divergence(p, p, dyn).abs().max() < 1e-10
    for seed in range(20):
        g = torch.Generator().manual_seed(seed)
        M, T, dU, dX = 2, 10, 2, 4
        A = torch.randn(M, T, dU, dU, generator=g, dtype=torch.float64)
        q = LinearGaussianPolicy(p.K + torch.randn(M, T, dU, dX, generator=g, dtype=torch.float64),
                                 p.k + torch.randn(M, T, dU, generator=g, dtype=torch.float64),
                                 A @ A.mT + 0.05 * torch.eye(dU, dtype=torch.float64))
        per_t = kl_divergence_per_t(q, p, dyn)
        assert bool((per_t >= -1e-12).all()) and bool((kl_divergence(p, q, dyn) >= 0).all())


def test_log_density_quadratic_form():
    """-log q(u|x) - (0.5 z'Pz + z'p) is the same constant for every z."""
    _, _, q, *_ = random_problem(M=2, T=3, dX=3, dU=2, seed=14)
    P, pv = policy_log_density_quadratic(q)
    g = torch.Generator().manual_seed(2)
    z = torch.randn(2, 50, 5, generator=g, dtype=torch.float64) * 3
    for t in range(3):
        nll = -_log_density(q, t, z[..., :3], z[..., 3:])
        quad = 0.5 * (z.unsqueeze(-2) @ P[:, t, None] @ z.unsqueeze(-1)).squeeze((-2, -1)) + (
            z * pv[:, t, None]).sum(-1)
        resid = nll - quad
        assert float((resid - resid[:, :1]).abs().max()) < 1e-9
