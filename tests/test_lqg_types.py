"""Validation, caching, selection and device/dtype moves of the LQG data types."""
import numpy as np
import pytest
import torch

from dgps.lqg import LinearGaussianDynamics, LinearGaussianPolicy, QuadraticCost
from tests.lqg_problems import random_problem



def _policy(M=2, T=3, dU=2, dX=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(M, T, dU, dU, generator=g, dtype=torch.float64)
    cov = A @ A.mT + 0.5 * torch.eye(dU, dtype=torch.float64)
    return LinearGaussianPolicy(torch.randn(M, T, dU, dX, generator=g, dtype=torch.float64),
                                torch.randn(M, T, dU, generator=g, dtype=torch.float64), cov)


def test_policy_caches_match_numpy():
    p = _policy()
    cov = p.cov.numpy()
    np.testing.assert_allclose(p.inv_cov.numpy(), np.linalg.inv(cov), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(p.logdet.numpy(), np.linalg.slogdet(cov)[1], rtol=1e-10)
    np.testing.assert_allclose((p.chol @ p.chol.mT).numpy(), cov, rtol=1e-12, atol=1e-12)
    assert (p.M, p.T, p.dU, p.dX) == (2, 3, 2, 3)
    assert p.dtype == torch.float64


def test_default_dtype_is_float64_and_to_moves_caches():
    p = LinearGaussianPolicy(torch.zeros(1, 2, 1, 2, dtype=torch.float32), [[[0.0], [0.0]]],
                             torch.ones(1, 2, 1, 1))
    assert p.K.dtype == p.k.dtype == p.cov.dtype == torch.float64
    q = p.to(dtype=torch.float32)
    assert q.inv_cov.dtype == q.logdet.dtype == torch.float32
    assert p.inv_cov.dtype == torch.float64  # immutable: original unchanged


def test_frozen():
    p = _policy()
    with pytest.raises(AttributeError):
        p.K = p.K


@pytest.mark.parametrize("field, make", [
    ("cov", lambda p: (p.K, p.k, -p.cov)),
    ("cov", lambda p: (p.K, p.k, p.cov + torch.triu(torch.ones_like(p.cov), 1))),
    ("k", lambda p: (p.K, p.k[..., :1], p.cov)),
    ("cov", lambda p: (p.K, p.k, p.cov[:, :2])),
    ("K", lambda p: (p.K[0], p.k, p.cov)),
    ("K", lambda p: (p.K * float("nan"), p.k, p.cov)),
])
def test_policy_rejects_bad_input(field, make):
    with pytest.raises(ValueError, match=f"^{field}:"):
        LinearGaussianPolicy(*make(_policy()))


def test_dynamics_and_cost_validation():
    dyn, cost, *_ = random_problem(M=2, T=4, dX=3, dU=2)
    args = dict(F=dyn.F, f=dyn.f, cov=dyn.cov, x0_mean=dyn.x0_mean, x0_cov=dyn.x0_cov)
    assert (dyn.M, dyn.T, dyn.dX, dyn.dU, dyn.dZ) == (2, 4, 3, 2, 5)
    for name, bad in [("x0_cov", -dyn.x0_cov), ("cov", dyn.cov[..., :2, :2]),
                      ("f", dyn.f[:, :3]), ("x0_mean", dyn.x0_mean[:1]),
                      ("F", dyn.F[..., :3])]:
        with pytest.raises(ValueError, match=f"^{name}:"):
            LinearGaussianDynamics(**{**args, name: bad})
    with pytest.raises(ValueError, match="^L:"):
        QuadraticCost(cost.L + torch.triu(torch.ones_like(cost.L), 1), cost.l, cost.c)
    with pytest.raises(ValueError, match="^c:"):
        QuadraticCost(cost.L, cost.l, cost.c[:, :2])
    # an indefinite cost Hessian is allowed (only symmetry is required)
    QuadraticCost(-cost.L, cost.l, cost.c)


def test_select_and_getitem():
    dyn, cost, prior, *_ = random_problem(M=3, T=4, dX=3, dU=2)
    s = prior.select([2, 0])
    assert torch.equal(s.K, prior.K[[2, 0]]) and torch.equal(s.inv_cov, prior.inv_cov[[2, 0]])
    assert prior[1].M == 1 and torch.equal(prior[1].k, prior.k[1:2])
    assert dyn.select(torch.tensor([False, True, True])).M == 2
    assert torch.equal(cost[0:2].L, cost.L[0:2])
    with pytest.raises(ValueError, match="^idx:"):
        prior.select(5)
