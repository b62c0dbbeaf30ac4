"""Forward pass (state-action marginals of a TVLG policy under linear-Gaussian dynamics) and the
Laplace expected cost (docs/design.md section 3.2).

The public functions take M-batched objects. The `*_batched` helpers take raw tensors with any
number of leading batch axes that broadcast against the dynamics' [M] axis (the dual solver uses
[M, C] candidates); the Python loop runs over t only.
This is the torch reference: it imports no kernel; the Warp twins live in dgps.lqg.fused and
are picked by dgps.lqg.backends.
"""
from __future__ import annotations

import torch

from dgps.lqg.types import LinearGaussianDynamics, LinearGaussianPolicy, QuadraticCost

__all__ = ["forward_pass", "expected_cost", "state_marginals", "expected_cost_batched",
           "laplace_expected_cost"]


def state_marginals(K: torch.Tensor, k: torch.Tensor, cov: torch.Tensor,
                    dyn: LinearGaussianDynamics, batch_dims: int = 0
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """State marginals of the policy (K, k, cov) under `dyn`.

    K [M, *B, T, dU, dX], k [M, *B, T, dU], cov [M, *B, T, dU, dU] with len(B) = batch_dims.
    Returns mu_x [M, *B, T, dX], S_x [M, *B, T, dX, dX]. Per step, with the closed-loop map
    A_bar = [Fx + Fu K, Fu k + f]: mu' = A_bar [mu; 1], S' = A S A' + Fu C Fu' + W.
    """
    T, dX, M = dyn.T, dyn.dX, dyn.M
    shp = (1,) * batch_dims
    tm = lambda z: z.movedim(batch_dims + 1, 0)  # noqa: E731  [M, *B, T, ...] -> [T, M, *B, ...]
    F = tm(dyn.F.reshape(M, *shp, T, dX, -1))
    f = tm(dyn.f.reshape(M, *shp, T, dX, 1))
    W = tm(dyn.cov.reshape(M, *shp, T, dX, dX))
    Fx_bar = torch.cat([F[..., :dX], f], -1)  # [T, M, *1, dX, dX+1]
    Fu = F[..., dX:]
    Kbar = torch.cat([tm(K), tm(k).unsqueeze(-1)], -1)  # [T, M, *B, dU, dX+1]
    Ct = tm(cov)
    lead = Kbar.shape[1:-2]
    mu = K.new_empty(T, *lead, dX + 1, 1)  # [mu; 1]
    S = K.new_empty(T, *lead, dX, dX)
    mu[..., dX, 0] = 1.0
    mu[0, ..., :dX, 0] = dyn.x0_mean.reshape(M, *shp, dX)
    S[0] = dyn.x0_cov.reshape(M, *shp, dX, dX)
    for t in range(T - 1):
        Fut = Fu[t]
        Ab = Fx_bar[t] + Fut @ Kbar[t]
        mu[t + 1, ..., :dX, :] = Ab @ mu[t]
        A = Ab[..., :dX]
        torch.add(A @ S[t] @ A.mT, Fut @ Ct[t] @ Fut.mT + W[t], out=S[t + 1])
    S = 0.5 * (S + S.mT)
    back = lambda z: z.movedim(0, batch_dims + 1)  # noqa: E731
    return back(mu[..., :dX, 0]), back(S)


def forward_pass(policy: LinearGaussianPolicy, dynamics: LinearGaussianDynamics
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """State-action marginals: mu [M, T, dZ], sigma [M, T, dZ, dZ] of z_t = [x_t; u_t]."""
    check_pair(policy, dynamics)
    K, k, C = policy.K, policy.k, policy.cov
    mu_x, S_x = state_marginals(K, k, C, dynamics)
    mu_u = (K @ mu_x.unsqueeze(-1)).squeeze(-1) + k
    KS = K @ S_x
    top = torch.cat([S_x, KS.mT], dim=-1)
    bot = torch.cat([KS, KS @ K.mT + C], dim=-1)
    sigma = torch.cat([top, bot], dim=-2)
    return torch.cat([mu_x, mu_u], dim=-1), 0.5 * (sigma + sigma.mT)


def expected_cost(mu: torch.Tensor, sigma: torch.Tensor, cost: QuadraticCost
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Laplace expected cost. mu [M, T, dZ], sigma [M, T, dZ, dZ] -> (total [M], per_t [M, T])."""
    if mu.shape != cost.l.shape or sigma.shape != cost.L.shape:
        raise ValueError(f"mu/sigma: expected shapes {list(cost.l.shape)}/{list(cost.L.shape)}, "
                         f"got {list(mu.shape)}/{list(sigma.shape)}")
    L, l, c = cost.L, cost.l, cost.c
    per_t = (0.5 * (mu.unsqueeze(-2) @ L @ mu.unsqueeze(-1)).squeeze(-1).squeeze(-1)
             + (l * mu).sum(-1) + c + 0.5 * (L * sigma).sum((-2, -1)))
    return per_t.sum(-1), per_t


def expected_cost_batched(K, k, cov, mu_x, S_x, cost: QuadraticCost, batch_dims: int = 0
                          ) -> torch.Tensor:
    """Expected cost [M, *B] from state marginals without forming the joint covariance.

    tr(L Sigma) = <Lxx, S> + 2 <Lux, K S> + <Luu, K S K' + C>.
    """
    M, T = cost.M, cost.T
    dX = mu_x.shape[-1]
    shp = (1,) * batch_dims
    L = cost.L.reshape(M, *shp, T, *cost.L.shape[-2:])
    l = cost.l.reshape(M, *shp, T, -1)
    c = cost.c.reshape(M, *shp, T)
    Lxx, Lux, Luu = L[..., :dX, :dX], L[..., dX:, :dX], L[..., dX:, dX:]
    mu_u = (K @ mu_x.unsqueeze(-1)).squeeze(-1) + k
    KS = K @ S_x
    quad_mean = ((mu_x.unsqueeze(-2) @ Lxx @ mu_x.unsqueeze(-1)).squeeze((-2, -1))
                 + 2 * (mu_u.unsqueeze(-2) @ Lux @ mu_x.unsqueeze(-1)).squeeze((-2, -1))
                 + (mu_u.unsqueeze(-2) @ Luu @ mu_u.unsqueeze(-1)).squeeze((-2, -1)))
    tr = ((Lxx * S_x).sum((-2, -1)) + 2 * (Lux * KS).sum((-2, -1))
          + (Luu * (KS @ K.mT + cov)).sum((-2, -1)))
    lin = (l[..., :dX] * mu_x).sum(-1) + (l[..., dX:] * mu_u).sum(-1)
    return (0.5 * quad_mean + lin + c + 0.5 * tr).sum(-1)


@torch.no_grad()  # a value, not a graph (as the Warp kernel's detached inputs)
def laplace_expected_cost(K: torch.Tensor, k: torch.Tensor, cov: torch.Tensor,
                          dyn: LinearGaussianDynamics, cost: QuadraticCost) -> torch.Tensor:
    """Laplace expected cost [M] of the policies (K [M, T, dU, dX], k, cov) under `dyn`: the
    reference `ExpectedCost` (dgps.lqg.backends), `state_marginals` + `expected_cost_batched`
    (any dtype and device). The Warp kernel beside it: `dgps.lqg.fused.warp_expected_cost`."""
    mu_x, S_x = state_marginals(K, k, cov, dyn)
    return expected_cost_batched(K, k, cov, mu_x, S_x, cost)


def check_pair(policy: LinearGaussianPolicy, dynamics: LinearGaussianDynamics) -> None:
    if (policy.M, policy.T, policy.dX, policy.dU) != (dynamics.M, dynamics.T, dynamics.dX,
                                                      dynamics.dU):
        raise ValueError(
            "policy/dynamics: (M, T, dX, dU) must agree, got "
            f"{(policy.M, policy.T, policy.dX, policy.dU)} vs "
            f"{(dynamics.M, dynamics.T, dynamics.dX, dynamics.dU)}")
