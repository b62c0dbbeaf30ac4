"""Laplace expected cost of given policies (`policy_expected_cost`): the Warp kernel against the
torch forward pass, against Monte-Carlo rollouts, and its failure behaviour."""
import pytest
import torch

from dgps.lqg import expected_cost, forward_pass
from dgps.lqg.backends import policy_expected_cost
from tests.lqg_problems import random_problem


@pytest.mark.parametrize("seed,dX,dU", [(0, 5, 2), (1, 6, 3), (2, 4, 1)])
def test_warp_kernel_equals_torch_forward_pass(seed, dX, dU):
    dyn, cost, prior, good, _ = random_problem(M=3, T=25, dX=dX, dU=dU, seed=seed)
    for pol in (prior, good):
        ref = expected_cost(*forward_pass(pol, dyn), cost)[0]
        for backend in ("warp", "torch"):
            got = policy_expected_cost(pol.K, pol.k, pol.cov, dyn, cost, backend=backend)
            assert got.shape == (3,)
            torch.testing.assert_close(got, ref, rtol=1e-11, atol=0)


def test_expected_cost_matches_monte_carlo_rollouts():
    """For a quadratic cost and Gaussian marginals the Laplace cost is exact: sampled trajectories
    of the policy under the dynamics must average to it within a few standard errors."""
    dyn, cost, pol, _, _ = random_problem(M=2, T=8, dX=3, dU=2, seed=4)
    exact = policy_expected_cost(pol.K, pol.k, pol.cov, dyn, cost, backend="warp")
    g = torch.Generator().manual_seed(0)
    N, dX = 200_000, dyn.dX
    chol = lambda S: torch.linalg.cholesky(S)  # noqa: E731
    eps = lambda *shape: torch.randn(*shape, generator=g, dtype=torch.float64)  # noqa: E731
    x = dyn.x0_mean[:, None] + (chol(dyn.x0_cov)[:, None] @ eps(2, N, dX, 1)).squeeze(-1)
    total = torch.zeros(2, N, dtype=torch.float64)
    for t in range(dyn.T):
        u = (pol.K[:, None, t] @ x.unsqueeze(-1)).squeeze(-1) + pol.k[:, None, t]
        u = u + (chol(pol.cov[:, t])[:, None] @ eps(2, N, pol.dU, 1)).squeeze(-1)
        z = torch.cat([x, u], -1)
        L, l, c = cost.L[:, None, t], cost.l[:, None, t], cost.c[:, None, t]
        total += 0.5 * (z.unsqueeze(-2) @ L @ z.unsqueeze(-1)).squeeze((-2, -1)) + (l * z).sum(-1) + c
        mean = (dyn.F[:, None, t] @ z.unsqueeze(-1)).squeeze(-1) + dyn.f[:, None, t]
        x = mean + (chol(dyn.cov[:, t])[:, None] @ eps(2, N, dX, 1)).squeeze(-1)
    mc, se = total.mean(1), total.std(1) / N ** 0.5
    assert bool(((mc - exact).abs() <= 4 * se).all()), (mc, exact, se)
    assert bool((se < 0.05 * exact.abs()).all())  # the check has power


def test_non_finite_policy_gives_non_finite_cost_on_that_condition_only():
    dyn, cost, pol, _, _ = random_problem(M=3, T=10, dX=4, dU=2, seed=5)
    K = pol.K.clone()
    K[1, 4, 0, 0] = float("nan")
    for backend in ("warp", "torch"):
        got = policy_expected_cost(K, pol.k, pol.cov, dyn, cost, backend=backend)
        assert not torch.isfinite(got[1]) and bool(torch.isfinite(got[[0, 2]]).all()), backend


def test_backend_is_validated():
    dyn, cost, pol, _, _ = random_problem(M=1, T=3, dX=2, dU=1, seed=0)
    with pytest.raises(ValueError, match="^backend:"):
        policy_expected_cost(pol.K, pol.k, pol.cov, dyn, cost, backend="numpy")
    f32 = [t.float() for t in (pol.K, pol.k, pol.cov)]
    with pytest.raises(ValueError, match="^backend:"):
        policy_expected_cost(*f32, dyn, cost, backend="warp")


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_warp_kernel_on_cuda_equals_cpu():
    dyn, cost, pol, _, _ = random_problem(M=3, T=25, dX=5, dU=2, seed=6)
    cpu = policy_expected_cost(pol.K, pol.k, pol.cov, dyn, cost, backend="warp")
    d, c, p = dyn.to("cuda"), cost.to("cuda"), pol.to("cuda")
    gpu = policy_expected_cost(p.K, p.k, p.cov, d, c, backend="warp")
    assert gpu.is_cuda
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=1e-11, atol=0)
