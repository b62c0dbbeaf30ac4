"""With eta = omega = nu = 0 the backward pass is the finite-horizon LQR (discrete Riccati)."""
import numpy as np
import torch

from dgps.lqg import QuadraticCost, backward_pass
from dgps.lqg.backward import backward_pass_batched, stack_terms
from dgps.lqg.kl import policy_log_density_quadratic
from tests.lqg_problems import random_problem



def _riccati_affine(A, B, f, L, l, T):
    """Independent numpy reference: standard Riccati on the augmented state [x; 1]."""
    dX, dU = B.shape
    At = np.block([[A, f[:, None]], [np.zeros((1, dX)), np.ones((1, 1))]])
    Bt = np.vstack([B, np.zeros((1, dU))])
    Lxx, Lxu, Luu = L[:dX, :dX], L[:dX, dX:], L[dX:, dX:]
    lx, lu = l[:dX], l[dX:]
    Q = np.block([[Lxx, lx[:, None]], [lx[None, :], np.zeros((1, 1))]])
    N = np.vstack([Lxu, lu[None, :]])  # cross term x~' N u
    P = np.zeros((dX + 1, dX + 1))
    gains, covs = [None] * T, [None] * T
    for t in range(T - 1, -1, -1):
        G = Luu + Bt.T @ P @ Bt
        H = Bt.T @ P @ At + N.T
        Kt = -np.linalg.solve(G, H)
        gains[t] = Kt
        covs[t] = np.linalg.inv(G)
        P = Q + At.T @ P @ At + H.T @ Kt
        P = 0.5 * (P + P.T)
    return gains, covs


def test_backward_pass_equals_riccati():
    T, dX, dU = 30, 4, 2
    dyn, cost, *_ = random_problem(M=2, T=T, dX=dX, dU=dU, seed=3, time_invariant=True)
    pol, ok = backward_pass(dyn, cost)
    assert bool(ok.all())
    for m in range(2):
        F = dyn.F[m, 0].numpy()
        gains, covs = _riccati_affine(F[:, :dX], F[:, dX:], dyn.f[m, 0].numpy(),
                                      cost.L[m, 0].numpy(), cost.l[m, 0].numpy(), T)
        for t in range(T):
            np.testing.assert_allclose(pol.K[m, t].numpy(), gains[t][:, :dX], rtol=1e-9, atol=1e-10)
            np.testing.assert_allclose(pol.k[m, t].numpy(), gains[t][:, dX], rtol=1e-9, atol=1e-10)
            np.testing.assert_allclose(pol.cov[m, t].numpy(), covs[t], rtol=1e-9, atol=1e-12)


def test_zero_multipliers_in_batched_sweep_match_plain_cost():
    """The [M, C] augmented sweep with eta = omega = nu = 0 (D -> weights [1, 0, 0, 0]) is the
    plain LQR, identically for every candidate column."""
    dyn, cost, prior, good, bad = random_problem(M=2, T=20, dX=3, dU=2, seed=4)
    st = stack_terms(cost, [policy_log_density_quadratic(q) for q in (prior, good, bad)], 3)
    w = torch.zeros(2, 3, 4, dtype=torch.float64)
    w[..., 0] = 1.0
    bp = backward_pass_batched(dyn, st, w)
    pol, _ = backward_pass(dyn, cost)
    for c in range(3):
        torch.testing.assert_close(bp.K[:, c], pol.K, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(bp.cov[:, c], pol.cov, rtol=1e-12, atol=1e-12)


def test_indefinite_quu_is_flagged_not_raised():
    dyn, cost, *_ = random_problem(M=3, T=10, dX=3, dU=2, seed=5)
    L = cost.L.clone()
    L[1, 4, 3:, 3:] = -10 * torch.eye(2, dtype=torch.float64)  # condition 1: Q_uu < 0 at t = 4
    pol, ok = backward_pass(dyn, QuadraticCost(L, cost.l, cost.c))
    assert ok.tolist() == [True, False, True]
    assert bool(torch.isfinite(pol.K).all()) and bool(torch.isfinite(pol.cov).all())


def test_stacked_terms_are_the_quadratics_in_augmented_coordinates():
    """0.5 z_bar' A z_bar with z_bar = [x; 1; u] equals 0.5 z'Lz + l'z with z = [x; u], for the
    cost and every extra term."""
    dX = 4
    _dyn, cost, prior, good, _ = random_problem(M=2, T=5, dX=dX, dU=3, seed=1)
    terms = [policy_log_density_quadratic(q) for q in (prior, good)]
    st = stack_terms(cost, terms, dX)
    n = cost.dZ + 1
    assert st.shape == (2, 5, 3, n * n)
    z = torch.randn(2, 5, cost.dZ, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    zb = torch.cat([z[..., :dX], torch.ones_like(z[..., :1]), z[..., dX:]], -1)
    for j, (L, l) in enumerate([(cost.L, cost.l)] + terms):
        A = st[:, :, j].reshape(2, 5, n, n)
        want = 0.5 * (z.unsqueeze(-2) @ L @ z.unsqueeze(-1)).squeeze((-2, -1)) + (l * z).sum(-1)
        got = 0.5 * (zb.unsqueeze(-2) @ A @ zb.unsqueeze(-1)).squeeze((-2, -1))
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(A, A.mT, rtol=1e-12, atol=1e-15)
