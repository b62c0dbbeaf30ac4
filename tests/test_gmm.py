"""Batched EM (dgps.dynamics.gmm): monotone objective, recovery of a known mixture, exact helpers."""

import math

import numpy as np
import pytest
import torch

from dgps.dynamics.gmm import GMM, fit_gmm, moment_match

DT = torch.float64


def _mixture(seed: int, P: int = 1500):
    """Three well-separated 2-D Gaussians with known weights, means, covariances."""
    g = torch.Generator().manual_seed(seed)
    w = torch.tensor([0.5, 0.3, 0.2], dtype=DT)
    mu = torch.tensor([[0.0, 0.0], [6.0, 1.0], [-2.0, 7.0]], dtype=DT)
    L = torch.tensor([[[1.0, 0.0], [0.5, 0.6]], [[0.4, 0.0], [-0.2, 1.2]], [[0.8, 0.0], [0.0, 0.3]]],
                     dtype=DT)
    lab = torch.multinomial(w, P, replacement=True, generator=g)
    z = mu[lab] + torch.einsum("pij,pj->pi", L[lab], torch.randn(P, 2, generator=g, dtype=DT))
    return z, w, mu, L @ L.mT


@pytest.mark.parametrize("K", [3, 6])
def test_em_never_decreases_objective(K):
    z, *_ = _mixture(0)
    gen = torch.Generator().manual_seed(1)
    # a slightly negative tolerance never stops early, not even at a fixed point, where roundoff
    # can make one iteration's change -1e-17
    _, hist = fit_gmm(z[None], n_clusters=K, iters=60, tol=-1e-12, reg=1e-3, generator=gen)
    h = hist[0]
    assert h.shape[0] == 61
    assert torch.isfinite(h).all()
    assert (h[1:] - h[:-1] >= -1e-10).all(), (h[1:] - h[:-1]).min()
    assert h[-1] > h[0] + 1e-3  # it actually improved


def test_em_recovers_known_mixture():
    z, w, mu, cov = _mixture(2, P=3000)
    gen = torch.Generator().manual_seed(3)
    gmm, _ = fit_gmm(z[None], n_clusters=3, iters=200, tol=1e-10, reg=1e-6, generator=gen)
    # match fitted components to true ones by nearest mean
    d = torch.cdist(mu, gmm.means[0])
    match = d.argmin(1)
    assert sorted(match.tolist()) == [0, 1, 2]
    # Monte-Carlo tolerances: ~4 standard errors at 3000 points
    assert torch.allclose(gmm.weights[0, match], w, atol=0.04)
    assert torch.allclose(gmm.means[0, match], mu, atol=0.15)
    assert torch.allclose(gmm.covs[0, match], cov, atol=0.2)


def test_zero_weight_points_are_ignored_and_batch_is_independent():
    z, *_ = _mixture(4, P=400)
    z2, *_ = _mixture(5, P=400)
    init, _ = fit_gmm(z[None], n_clusters=3, iters=3, generator=torch.Generator().manual_seed(0))
    ref, _ = fit_gmm(z[None], n_clusters=3, iters=20, tol=0.0, init=init)
    # batch of 2: set 0 = z padded with 100 garbage points of weight 0; set 1 unrelated
    pad = torch.full((100, 2), 1e3, dtype=DT)
    zb = torch.stack([torch.cat([z, pad]), torch.cat([z2, z2[:100]])])
    wb = torch.stack([torch.cat([torch.ones(400, dtype=DT), torch.zeros(100, dtype=DT)]),
                      torch.ones(500, dtype=DT)])
    init2 = GMM(init.weights.expand(2, -1), init.means.expand(2, -1, -1), init.covs.expand(2, -1, -1, -1))
    out, _ = fit_gmm(zb, wb, n_clusters=3, iters=20, tol=0.0, init=init2)
    assert torch.allclose(out.means[0], ref.means[0], atol=1e-8)
    assert torch.allclose(out.covs[0], ref.covs[0], atol=1e-8)
    assert torch.allclose(out.weights[0], ref.weights[0], atol=1e-10)


def test_responsibilities_match_direct_densities():
    z, *_ = _mixture(6, P=50)
    gmm, _ = fit_gmm(z[None], n_clusters=3, iters=10, generator=torch.Generator().manual_seed(0))
    r = gmm.responsibilities(z[None])[0]
    dens = torch.stack([gmm.weights[0, k] * torch.distributions.MultivariateNormal(
        gmm.means[0, k], gmm.covs[0, k]).log_prob(z).exp() for k in range(3)], -1)
    assert torch.allclose(r, dens / dens.sum(-1, keepdim=True), atol=1e-10)
    ll = gmm.log_likelihood(z[None])[0]
    assert torch.allclose(ll, dens.sum(-1).log().mean(), atol=1e-10)


def test_deterministic_given_generator():
    z, *_ = _mixture(7, P=300)
    a, ha = fit_gmm(z[None], n_clusters=4, generator=torch.Generator().manual_seed(9))
    b, hb = fit_gmm(z[None], n_clusters=4, generator=torch.Generator().manual_seed(9))
    assert torch.equal(a.means, b.means) and torch.equal(ha, hb)


def test_moment_match_formula():
    g = torch.Generator().manual_seed(0)
    K, D = 4, 3
    A = torch.randn(1, K, D, D, generator=g, dtype=DT)
    gmm = GMM(torch.full((1, K), 0.25, dtype=DT), torch.randn(1, K, D, generator=g, dtype=DT),
              A @ A.mT + 0.1 * torch.eye(D, dtype=DT))
    p = torch.softmax(torch.randn(1, 5, K, generator=g, dtype=DT), -1)
    mu0, phi = moment_match(gmm, p)
    m, c = gmm.means[0].numpy(), gmm.covs[0].numpy()
    for s in range(5):
        ps = p[0, s].numpy()
        mref = (ps[:, None] * m).sum(0)
        cref = sum(ps[k] * (c[k] + np.outer(m[k] - mref, m[k] - mref)) for k in range(K))
        np.testing.assert_allclose(mu0[0, s].numpy(), mref, atol=1e-12)
        np.testing.assert_allclose(phi[0, s].numpy(), cref, atol=1e-12)


def test_bad_input_raises():
    with pytest.raises(ValueError, match="z"):
        fit_gmm(torch.zeros(5, 2, dtype=DT))
    with pytest.raises(ValueError, match="w"):
        fit_gmm(torch.zeros(1, 5, 2, dtype=DT), -torch.ones(1, 5, dtype=DT))


def test_safe_cholesky_rescues_semidefinite_elements():
    from dgps.dynamics.gmm import safe_cholesky
    a = torch.stack([torch.eye(3, dtype=DT), torch.ones(3, 3, dtype=DT)])  # second is rank 1
    L = safe_cholesky(a)
    assert torch.isfinite(L).all()
    assert torch.allclose(L[0], torch.eye(3, dtype=DT))
    assert torch.allclose(L[1] @ L[1].T, a[1], atol=1e-6)


def _ill_conditioned(D=12, K=4, Q=400, seed=0):
    """Components with covariance eigenvalues from 1e-6 to 10 (as the dynamics tuples' nearly
    dependent coordinates give), points around them and far away."""
    g = torch.Generator().manual_seed(seed)
    Qm, _ = torch.linalg.qr(torch.randn(K, D, D, generator=g, dtype=DT))
    ev = torch.logspace(-6, 1, D, dtype=DT)
    covs = (Qm * ev) @ Qm.mT
    covs = 0.5 * (covs + covs.mT)
    means = torch.randn(K, D, generator=g, dtype=DT)
    z = torch.cat([means[torch.arange(Q) % K] + 0.1 * torch.randn(Q, D, generator=g, dtype=DT),
                   3.0 * torch.randn(Q // 4, D, generator=g, dtype=DT)])
    w = torch.softmax(torch.randn(K, generator=g, dtype=DT), -1)
    return z, GMM(w[None], means[None], covs[None])


def test_component_log_prob_matches_direct_densities_when_ill_conditioned():
    # the E-step's expanded quadratic form against torch's whitened log-density
    from dgps.dynamics.gmm import _component_log_prob, safe_cholesky

    z, gmm = _ill_conditioned()
    lp = _component_log_prob(z[None], gmm.weights.log(), gmm.means, safe_cholesky(gmm.covs))[0]
    ref = torch.stack([gmm.weights[0, k].log() + torch.distributions.MultivariateNormal(
        gmm.means[0, k], gmm.covs[0, k]).log_prob(z) for k in range(gmm.K)], -1)
    assert torch.allclose(lp, ref, rtol=1e-9, atol=1e-7), (lp - ref).abs().max()


def test_m_step_moments_and_chunked_features_match_direct_sums():
    from dgps.dynamics.gmm import _Features, _m_step

    g = torch.Generator().manual_seed(1)
    B, P, D, K = 2, 20000, 5, 3  # > one chunk of rows
    z = torch.randn(B, P, D, generator=g, dtype=DT) * 2 + 1
    wr = torch.rand(B, P, K, generator=g, dtype=DT)
    psi = torch.tensor([1e-3, 2e-3], dtype=DT)
    whole, chunked = _Features(z), _Features(z, cache_bytes=0)
    assert whole.step == P and chunked.step < P
    pi, mu, cov = _m_step(whole, wr, psi)
    nk = wr.sum(1)
    mu_ref = torch.einsum("bpk,bpd->bkd", wr, z) / nk[..., None]
    dz = z[:, :, None] - mu_ref[:, None]  # [B, P, K, D], centred: no cancellation
    cov_ref = (torch.einsum("bpk,bpkd,bpke->bkde", wr, dz, dz) + psi[:, None, None, None] * torch.eye(D, dtype=DT)
               ) / nk[..., None, None]
    assert torch.allclose(pi, nk / nk.sum(-1, keepdim=True), atol=1e-14)
    assert torch.allclose(mu, mu_ref, atol=1e-12) and torch.allclose(cov, cov_ref, atol=1e-11)
    for a, b in zip(_m_step(chunked, wr, psi), (pi, mu, cov)):
        assert torch.allclose(a, b, rtol=1e-12, atol=1e-13)


def test_floored_logsumexp_and_responsibilities_equal_torch():
    """The EM's exp floor (e^-700, to keep exp off libm's slow path for very negative arguments)
    changes nothing a sum can see: logsumexp bitwise torch's, responsibilities bitwise torch's
    exp where that is normal, 0 below the floor, NaN kept."""
    from dgps.dynamics.gmm import _logsumexp, _responsibilities

    g = torch.Generator().manual_seed(0)
    lp = torch.randn(3, 500, 20, generator=g, dtype=torch.float64) * 400.0  # most terms far below the max
    lp[0, :, 3] = -math.inf  # an empty component (log weight -inf)
    lp[1, 7] = -math.inf  # a row of -inf
    lse = _logsumexp(lp)
    ref = torch.logsumexp(lp, -1)
    assert torch.equal(lse[torch.isfinite(ref)], ref[torch.isfinite(ref)]) and lse[1, 7] == -math.inf
    lp[2, 9, 0] = math.nan
    lse = _logsumexp(lp)
    assert torch.isnan(lse[2, 9])
    r = _responsibilities(lp, lse)
    d = lp - lse[..., None]
    exact = torch.exp(d)
    normal = d >= -700.0
    assert torch.equal(r[normal], exact[normal]) and not r[d < -700.0].any()
    assert torch.isnan(r[2, 9]).all()
    assert torch.allclose(r[torch.isfinite(lse)].sum(-1), torch.ones((), dtype=DT), rtol=1e-12, atol=0)
