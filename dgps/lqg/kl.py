"""KL divergence between trajectory distributions sharing dynamics and initial state, and the
quadratic form of -log q(u|x) (docs/design.md section 3.3).

KL(p||q) = sum_t E_{x~p_t} KL(N(K_p x + k_p, C_p) || N(K_q x + k_q, C_q)); the state marginals are
those of p (the new distribution).
"""
from __future__ import annotations

import torch

from dgps.lqg.forward import check_pair, state_marginals
from dgps.lqg.types import LinearGaussianDynamics, LinearGaussianPolicy

__all__ = ["kl_divergence", "kl_divergence_per_t", "policy_log_density_quadratic", "kl_terms", "kl_pieces"]


def kl_pieces(K, k, cov, logdet, mu_x, S_x, q: LinearGaussianPolicy, batch_dims: int = 0
              ) -> dict[str, torch.Tensor]:
    """The pieces of the per-step KL(p_t || q_t), each [M, *B, T] (shapes as in `kl_terms`):
    tr_cov = tr(C_q^-1 C_p), logdet_q = log det C_q, mean = m' C_q^-1 m with m = dK mu_x + dk
    (the means' offset at p's mean state) and feedback = tr(C_q^-1 dK S_x dK') (p's state spread
    through the gains' difference). KL_t = 0.5 (tr_cov - dU + logdet_q - logdet_p + mean + feedback)."""
    M, T, dU, dX = q.M, q.T, q.dU, q.dX
    shp = (1,) * batch_dims
    Lq = q.inv_cov.reshape(M, *shp, T, dU, dU)
    dK = K - q.K.reshape(M, *shp, T, dU, dX)
    dk = k - q.k.reshape(M, *shp, T, dU)
    m = (dK @ mu_x.unsqueeze(-1)).squeeze(-1) + dk
    return {"tr_cov": (Lq * cov).sum((-2, -1)), "logdet_q": q.logdet.reshape(M, *shp, T),
            "mean": (m.unsqueeze(-2) @ Lq @ m.unsqueeze(-1)).squeeze((-2, -1)),
            "feedback": ((Lq @ dK) * (dK @ S_x)).sum((-2, -1))}


def kl_terms(K, k, cov, logdet, mu_x, S_x, q: LinearGaussianPolicy, batch_dims: int = 0
             ) -> torch.Tensor:
    """Per-step KL(p_t || q_t) under p's state marginals.

    K [M, *B, T, dU, dX], k [M, *B, T, dU], cov [M, *B, T, dU, dU], logdet [M, *B, T],
    mu_x [M, *B, T, dX], S_x [M, *B, T, dX, dX]; q is M-batched. Returns [M, *B, T].
    """
    p = kl_pieces(K, k, cov, logdet, mu_x, S_x, q, batch_dims)
    return 0.5 * (p["tr_cov"] - q.dU + p["logdet_q"] - logdet + p["mean"] + p["feedback"])


def kl_divergence_per_t(p: LinearGaussianPolicy, q: LinearGaussianPolicy,
                        dynamics: LinearGaussianDynamics) -> torch.Tensor:
    """Per-step KL(p||q) [M, T] (state marginals of p under `dynamics`)."""
    check_pair(p, dynamics)
    check_pair(q, dynamics)
    mu_x, S_x = state_marginals(p.K, p.k, p.cov, dynamics)
    return kl_terms(p.K, p.k, p.cov, p.logdet, mu_x, S_x, q)


def kl_divergence(p: LinearGaussianPolicy, q: LinearGaussianPolicy,
                  dynamics: LinearGaussianDynamics) -> torch.Tensor:
    """KL(p||q) between trajectory distributions, summed over t: [M]."""
    return kl_divergence_per_t(p, q, dynamics).sum(-1)


def policy_log_density_quadratic(q: LinearGaussianPolicy) -> tuple[torch.Tensor, torch.Tensor]:
    """-log q(u|x) = 0.5 z' P z + z' p + const with z = [x; u].

    Returns P [M, T, dZ, dZ] = [[K' Lq K, -K' Lq], [-Lq K, Lq]] and p [M, T, dZ] = [K' Lq k; -Lq k].
    """
    Lq, K, k = q.inv_cov, q.K, q.k
    LK = Lq @ K  # [M, T, dU, dX]
    top = torch.cat([K.mT @ LK, -LK.mT], dim=-1)
    bot = torch.cat([-LK, Lq], dim=-1)
    P = torch.cat([top, bot], dim=-2)
    Lk = (Lq @ k.unsqueeze(-1)).squeeze(-1)
    p = torch.cat([(K.mT @ Lk.unsqueeze(-1)).squeeze(-1), -Lk], dim=-1)
    return 0.5 * (P + P.mT), p
