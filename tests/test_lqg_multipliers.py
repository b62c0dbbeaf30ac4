"""Signs and optimality of the augmented backward pass: monotone KLs in each multiplier, the prior
limit, and the dual gradient (Danskin) equal to the KLs by finite differences."""
import torch

from dgps.lqg import evaluate_multipliers, kl_divergence
from tests.lqg_problems import random_problem


PROB = dict(M=2, T=30, dX=4, dU=2, seed=21, good_shift=0.3, bad_shift=0.3, cost_scale=0.01)


def _eval(eta, omega=None, nu=None, prob=None):
    dyn, cost, prior, good, bad = prob or random_problem(**PROB)
    f = lambda v: torch.as_tensor(v, dtype=torch.float64).expand(2, -1).clone()  # noqa: E731
    e = f(eta)
    st, bp = evaluate_multipliers(dyn, cost, prior, good, bad, e,
                                  None if omega is None else f(omega), None if nu is None else f(nu))
    assert bool(st["ok"].all())
    return st, bp, prior


def test_large_eta_converges_to_prior():
    st, bp, prior = _eval(torch.logspace(0, 8, 9, dtype=torch.float64))
    kl = st["kl_prior"]
    assert bool((kl[:, 1:] < kl[:, :-1]).all())  # strictly decreasing in eta
    assert float(kl[:, -1].max()) < 1e-8
    dK = (bp.K - prior.K[:, None]).flatten(2).norm(dim=-1)
    dk = (bp.k - prior.k[:, None]).flatten(2).norm(dim=-1)
    dC = (bp.cov - prior.cov[:, None]).flatten(2).norm(dim=-1)
    for d in (dK, dk, dC):
        assert bool((d[:, 1:] <= d[:, :-1] * 1.01).all()) and float(d[:, -1].max()) < 1e-5


def test_kl_prior_decreases_in_eta():
    st, *_ = _eval(torch.logspace(-1, 3, 25, dtype=torch.float64))
    assert bool((st["kl_prior"].diff(dim=1) < 0).all())


def test_kl_good_decreases_in_omega():
    om = torch.linspace(0, 2.0, 11, dtype=torch.float64)
    st, *_ = _eval(torch.full((11,), 1.0, dtype=torch.float64), om, torch.zeros(11))
    assert bool((st["kl_good"].diff(dim=1) < 0).all())


def test_kl_bad_increases_in_nu():
    nu = torch.linspace(0, 0.6, 11, dtype=torch.float64)
    st, *_ = _eval(torch.full((11,), 3.0, dtype=torch.float64), torch.zeros(11), nu)
    assert bool((st["kl_bad"].diff(dim=1) > 0).all())


def test_dual_gradient_equals_kls():
    """g(eta, omega, nu) = E[l] + eta KL_prior + omega KL_good - nu KL_bad at the Lagrangian
    minimizer; its partial derivatives must be KL_prior, KL_good, -KL_bad."""
    prob = random_problem(**PROB)
    x0 = torch.tensor([2.0, 0.05, 0.3], dtype=torch.float64)
    st0, bp, _ = _eval(x0[:1], x0[1:2], x0[2:], prob)
    h = 1e-5
    for i, expect in enumerate([st0["kl_prior"], st0["kl_good"], -st0["kl_bad"]]):
        xs = torch.stack([x0, x0])
        xs[0, i] += h
        xs[1, i] -= h
        st, *_ = _eval(xs[:, 0], xs[:, 1], xs[:, 2], prob)
        fd = (st["dual"][:, 0] - st["dual"][:, 1]) / (2 * h)
        torch.testing.assert_close(fd, expect[:, 0], rtol=1e-5, atol=1e-6)
    # the reported KLs are those of the returned policy
    dyn, _, prior, good, bad = prob
    pol = bp.pick(torch.zeros(2, dtype=torch.long))
    torch.testing.assert_close(kl_divergence(pol, bad, dyn), st0["kl_bad"][:, 0])
