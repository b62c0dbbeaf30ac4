"""Batched max-entropy LQG backward pass for the augmented cost (docs/design.md sections 3.4-3.5).

For multipliers of shape [M, C] (C candidates per condition) the augmented cost
    L~ = (L + eta P_prior + omega P_good - nu P_bad) / D,  D = eta + omega - nu
is assembled per step inside the sweep (never stored for all t), so the M*C candidate problems
share one Python loop over t. Per candidate, from t = T-1 down to 0 with V = 0, v = 0:
    Q_zz = L~ + F' V F,  Q_z = l~ + F' (V f + v),
    K = -Q_uu^{-1} Q_ux,  k = -Q_uu^{-1} Q_u,  C_new = Q_uu^{-1},
    V = Q_xx + Q_xu K (symmetrized),  v = Q_x + Q_xu k.
A candidate whose Q_uu is not positive definite at some t (torch.linalg.cholesky_ex status) or whose
D <= 0 is flagged `ok = False`; its outputs are replaced by finite placeholders (K = 0, k = 0,
C = I), never an exception or NaN.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from dgps.lqg.types import LinearGaussianDynamics, LinearGaussianPolicy, QuadraticCost

__all__ = ["backward_pass", "backward_pass_batched", "BatchedPolicy", "stack_terms", "finish_policy"]


@dataclass(frozen=True)
class BatchedPolicy:
    """Candidate TVLG policies: K [M, C, T, dU, dX], k [M, C, T, dU], cov [M, C, T, dU, dU],
    prec_chol [M, C, T, dU, dU] (lower Cholesky factor of Q_uu = cov^{-1}), logdet [M, C, T]
    (log det cov), ok [M, C]."""

    K: torch.Tensor
    k: torch.Tensor
    cov: torch.Tensor
    prec_chol: torch.Tensor
    logdet: torch.Tensor
    ok: torch.Tensor

    def pick(self, c: torch.Tensor) -> LinearGaussianPolicy:
        """Policy [M] made of candidate c[m] of each condition m (c: long [M])."""
        m = torch.arange(self.K.shape[0], device=self.K.device)
        cov = self.cov[m, c]
        return LinearGaussianPolicy(self.K[m, c], self.k[m, c], cov, validate=False,
                                    inv_cov=_prec(self.prec_chol[m, c]))


def _prec(prec_chol: torch.Tensor) -> torch.Tensor:
    return prec_chol @ prec_chol.mT


def stack_terms(cost: QuadraticCost, terms: list[tuple[torch.Tensor, torch.Tensor]],
                dX: int) -> torch.Tensor:
    """Stacks the cost and the extra quadratic terms as augmented matrices.

    Each term 0.5 z'Lz + l'z becomes 0.5 z_bar' L_bar z_bar with z_bar = [x; 1; u] and
    L_bar = [[Lxx, lx, Lxu], [lx', 0, lu'], [Lux, lu, Luu]]. Returns [M, T, n, (dZ+1)^2],
    n = 1 + len(terms).
    """
    M, T, dZ = cost.M, cost.T, cost.dZ
    n = dZ + 1
    pairs = [(cost.L, cost.l)] + list(terms)
    out = cost.L.new_empty(M, T, len(pairs), n, n)
    for j, (L, l) in enumerate(pairs):  # block copies into the [x, 1, u] order (no gathers)
        A = out[:, :, j]
        A[..., :dX, :dX] = L[..., :dX, :dX]
        A[..., :dX, dX + 1:] = L[..., :dX, dX:]
        A[..., dX + 1:, :dX] = L[..., dX:, :dX]
        A[..., dX + 1:, dX + 1:] = L[..., dX:, dX:]
        A[..., :dX, dX] = l[..., :dX]
        A[..., dX + 1:, dX] = l[..., dX:]
        A[..., dX, :dX] = l[..., :dX]
        A[..., dX, dX + 1:] = l[..., dX:]
        A[..., dX, dX] = 0.0
    return out.reshape(M, T, len(pairs), n * n)


def augmented_dynamics(dynamics: LinearGaussianDynamics) -> torch.Tensor:
    """F_bar [M, T, dX+1, dZ+1] with x_bar' = F_bar z_bar, x_bar = [x; 1], z_bar = [x; 1; u]."""
    M, T, dX = dynamics.M, dynamics.T, dynamics.dX
    F, f = dynamics.F, dynamics.f
    top = torch.cat([F[..., :dX], f.unsqueeze(-1), F[..., dX:]], -1)
    bot = torch.zeros(M, T, 1, dynamics.dZ + 1, dtype=F.dtype, device=F.device)
    bot[..., 0, dX] = 1.0
    return torch.cat([top, bot], -2)


def backward_pass_batched(dynamics: LinearGaussianDynamics, stacked: torch.Tensor,
                          weights: torch.Tensor, valid: torch.Tensor | None = None
                          ) -> BatchedPolicy:
    """Backward pass for the costs sum_j weights[m, c, j] * term_j (term 0 is the task cost).

    dynamics [M]; stacked [M, T, n, (dZ+1)^2] from `stack_terms`; weights [M, C, n] (already
    divided by D); valid [M, C] bool marks candidates allowed at all (e.g. D > 0).
    The value function is carried in augmented form V_bar = [[V, v], [v', const]] so that each
    step is two batched products with F_bar (the C candidates of a condition are stacked as rows
    of one matrix product with that condition's F_bar).
    """
    M, T, dX, dU, dZ = dynamics.M, dynamics.T, dynamics.dX, dynamics.dU, dynamics.dZ
    a, n = dX + 1, dZ + 1
    C = weights.shape[1]
    dev, dt = weights.device, weights.dtype
    Fb = augmented_dynamics(dynamics).to(dt).transpose(0, 1).contiguous()  # [T, M, a, n]
    St = stacked.transpose(0, 1).contiguous()  # [T, M, n_terms, n*n]
    G_all = torch.empty(T, M, C, dU, a, dtype=dt, device=dev)  # -[K, k]
    R_all = torch.empty(T, M, C, dU, dU, dtype=dt, device=dev)
    fail = torch.zeros(M, C, dtype=torch.bool, device=dev)
    eye = torch.eye(dU, dtype=dt, device=dev)
    V = None
    for t in range(T - 1, -1, -1):
        Q = (weights @ St[t]).view(M, C, n, n)
        if V is not None:  # V_T = 0: the last step has no future
            Ft = Fb[t]
            VF = (V.reshape(M, C * a, a) @ Ft).view(M, C, a, n)
            Q = Q + (VF.mT.reshape(M, C * n, a) @ Ft).view(M, C, n, n)  # F'VF (V symmetric)
        R, info = torch.linalg.cholesky_ex(Q[..., a:, a:])
        bad = info != 0
        fail |= bad
        R = torch.where(bad[..., None, None], eye, R)
        sol = torch.cholesky_solve(Q[..., a:, :a], R)  # Q_uu^{-1} [Q_ux, Q_u1] = -[K, k]
        V = Q[..., :a, :a] - Q[..., :a, a:] @ sol
        V = 0.5 * (V + V.mT)
        G_all[t] = sol
        R_all[t] = R
    ok = ~fail
    if valid is not None:
        ok &= valid
    return finish_policy(G_all.permute(1, 2, 0, 3, 4), R_all.permute(1, 2, 0, 3, 4), ok, dX)


def finish_policy(G: torch.Tensor, R: torch.Tensor, ok: torch.Tensor, dX: int) -> BatchedPolicy:
    """BatchedPolicy from the sweep's raw outputs G = Q_uu^{-1} [Q_ux, Q_u1] [M, C, T, dU, dX+1]
    and R = chol(Q_uu) [M, C, T, dU, dU]; candidates with ok [M, C] False or non-finite values get
    the finite placeholders K = 0, k = 0, C = I."""
    dU = R.shape[-1]
    eye = torch.eye(dU, dtype=R.dtype, device=R.device)
    ok = ok & torch.isfinite(G).flatten(2).all(-1) & torch.isfinite(R).flatten(2).all(-1)
    G = torch.where(ok[:, :, None, None, None], G, 0.0)
    R = torch.where(ok[:, :, None, None, None], R, eye)
    K_all = -G[..., :dX]
    k_all = -G[..., dX]
    cov = torch.cholesky_inverse(R)
    cov = 0.5 * (cov + cov.mT)
    logdet = -2.0 * torch.diagonal(R, dim1=-2, dim2=-1).log().sum(-1)
    return BatchedPolicy(K_all, k_all, cov, R, logdet, ok)


def backward_pass(dynamics: LinearGaussianDynamics, cost_augmented: QuadraticCost
                  ) -> tuple[LinearGaussianPolicy, torch.Tensor]:
    """Max-entropy LQG solution of one (already augmented) cost per condition.

    Returns the policy [M] (C = Q_uu^{-1}) and ok [M] (False where Q_uu was not positive definite;
    that condition's policy is the placeholder K = 0, k = 0, C = I).
    """
    if cost_augmented.M != dynamics.M or cost_augmented.T != dynamics.T or \
            cost_augmented.dZ != dynamics.dZ:
        raise ValueError("cost_augmented: (M, T, dZ) must match the dynamics, got "
                         f"{(cost_augmented.M, cost_augmented.T, cost_augmented.dZ)} vs "
                         f"{(dynamics.M, dynamics.T, dynamics.dZ)}")
    stacked = stack_terms(cost_augmented, [], dynamics.dX)
    w = torch.ones(dynamics.M, 1, 1, dtype=stacked.dtype, device=stacked.device)
    bp = backward_pass_batched(dynamics, stacked, w)
    return bp.pick(torch.zeros(dynamics.M, dtype=torch.long, device=stacked.device)), bp.ok[:, 0]
