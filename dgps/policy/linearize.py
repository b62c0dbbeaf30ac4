"""Linearized global policy pbar (Algorithm 1 step 5) and the per-time-step regression it shares
with the good/bad fits.

Regression at each (m, t) over the N usable samples, with sample means xbar, ybar and scatters
Sxx = sum (x - xbar)(x - xbar)', Syx = sum (y - ybar)(x - xbar)':
    R = diag(diag(Sxx)) + N * 1e-6 * diag(x_scale^2)                  (prior scale, per (m, t))
    K = (Syx + lam K0 R) (Sxx + lam R)^-1,   k = ybar - K xbar
i.e. a ridge (Gaussian prior on K centred at K0, lam = prior_strength) measured relative to each
state dimension's own spread, so it is scale-free and weak for small lam; directions with no
spread (all samples equal, e.g. t = 0) get K = K0. K0 = 0 ("zero") or the mean autograd
Jacobian of the network at the samples ("jacobian"). For data that is exactly linear the fit is
exact when K0 is the true K, and within O(lam) of it when N > dX and K0 = 0.
"""
from __future__ import annotations

from typing import Literal

import torch
from torch import nn

from dgps.dynamics.gmm import safe_cholesky
from dgps.lqg import LinearGaussianPolicy
from dgps.task.sampling import SampleBatch

__all__ = ["fit_linear_gaussian", "linearize_policy", "network_outputs", "network_jacobians"]


def _masked(x: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    """Zero the rows of unusable samples (x [M, N, ...], ok [M, N]) so NaN never enters a sum."""
    shape = ok.shape + (1,) * (x.dim() - 2)
    return torch.where(ok.reshape(shape), x, torch.zeros((), dtype=x.dtype, device=x.device))


def fit_linear_gaussian(x: torch.Tensor, y: torch.Tensor, ok: torch.Tensor, prior_strength: float = 1e-4,
                        K0: torch.Tensor | None = None, x_scale: torch.Tensor | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-(m, t) regression y ~ K x + k (formula in the module doc), float64.

    x [M, N, T, dX], y [M, N, T, dU], ok [M, N] bool, K0 [M, T, dU, dX] or None (zero),
    x_scale [dX] (default: std of all usable states).
    Returns K [M, T, dU, dX], k [M, T, dU], resid_cov [M, T, dU, dU] (biased residual covariance,
    PSD, may be singular). A condition with no usable sample gets K = K0, k = 0.
    """
    if x.dim() != 4 or y.dim() != 4 or x.shape[:3] != y.shape[:3]:
        raise ValueError(f"x, y: expected [M, N, T, dX] and [M, N, T, dU] with equal M, N, T, got "
                         f"{list(x.shape)} and {list(y.shape)}")
    M, N, T, dX = x.shape
    dU = y.shape[-1]
    if tuple(ok.shape) != (M, N):
        raise ValueError(f"ok: expected shape [M, N] = [{M}, {N}], got {list(ok.shape)}")
    x = _masked(x.to(torch.float64), ok)
    y = _masked(y.to(torch.float64), ok)
    w = ok.to(torch.float64)
    n = w.sum(1)  # [M]
    wn = w / n.clamp_min(1)[:, None]
    xbar = torch.einsum("mn,mntd->mtd", wn, x)
    ybar = torch.einsum("mn,mntd->mtd", wn, y)
    dx = (x - xbar[:, None]) * w[:, :, None, None]
    dy = (y - ybar[:, None]) * w[:, :, None, None]
    sxx = torch.einsum("mnti,mntj->mtij", dx, dx)
    syx = torch.einsum("mnti,mntj->mtij", dy, dx)
    if x_scale is None:
        flat = x[ok]  # [n_ok, T, dX]
        x_scale = (flat.reshape(-1, dX).std(0, correction=0) if flat.numel()
                   else torch.ones(dX, dtype=x.dtype, device=x.device))
    x_scale = torch.as_tensor(x_scale, dtype=torch.float64, device=x.device).reshape(dX)
    x_scale = torch.maximum(x_scale, (1e-3 * x_scale.max()).clamp_min(1e-8))
    r = torch.diagonal(sxx, dim1=-2, dim2=-1) + 1e-6 * n[:, None, None] * x_scale.square()  # [M, T, dX]
    lam = float(prior_strength)
    if lam < 0:
        raise ValueError(f"prior_strength: must be >= 0, got {prior_strength}")
    a = sxx + torch.diag_embed(lam * r)
    # lam = 0 with too few samples leaves a singular system; keep a relative floor so it is solvable
    a = a + torch.diag_embed(1e-12 * r)
    rhs = syx
    if K0 is not None:
        K0 = K0.to(torch.float64)
        if tuple(K0.shape) != (M, T, dU, dX):
            raise ValueError(f"K0: expected shape [M, T, dU, dX] = {[M, T, dU, dX]}, got {list(K0.shape)}")
        rhs = rhs + K0 * (lam + 1e-12) * r[..., None, :]
    chol = safe_cholesky(a)
    K = torch.cholesky_solve(rhs.mT, chol).mT  # a symmetric: K = rhs a^-1
    k = ybar - torch.einsum("mtij,mtj->mti", K, xbar)
    res = (y - torch.einsum("mtij,mntj->mnti", K, x) - k[:, None]) * w[:, :, None, None]
    resid_cov = torch.einsum("mnti,mntj->mtij", res, res) / n.clamp_min(1)[:, None, None, None]
    return K, k, 0.5 * (resid_cov + resid_cov.mT)


@torch.no_grad()
def network_outputs(policy_net: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """mu_theta at states x [..., dX] -> [..., dU] float64 (non-finite inputs give 0 rows)."""
    fin = torch.isfinite(x).all(-1, keepdim=True)
    xs = torch.where(fin, x, torch.zeros((), dtype=x.dtype, device=x.device))
    return policy_net(xs).to(torch.float64)


def network_jacobians(policy_net: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """d mu_theta / dx at states x [S, dX] -> [S, dU, dX] float64 (torch.func.jacrev + vmap)."""
    def single(xi: torch.Tensor) -> torch.Tensor:
        return policy_net(xi[None])[0]

    return torch.func.vmap(torch.func.jacrev(single))(x).to(torch.float64)


def linearize_policy(policy_net: nn.Module, samples: SampleBatch, cov: torch.Tensor | None = None,
                     method: Literal["regression", "jacobian"] = "regression",
                     prior_strength: float = 1e-4,
                     prior: Literal["zero", "jacobian"] = "zero") -> LinearGaussianPolicy:
    """pbar: the global policy linearized around each condition's samples.

    samples [M, N, T, ...]; cov: Sigma_theta [dU, dU] or [M, T, dU, dU] (default the network's
    `action_cov` buffer) broadcast over [M, T].
    method "regression": fit_linear_gaussian of mu_theta(x) on x (prior K0 = 0 or, with
    prior="jacobian", the mean autograd Jacobian). method "jacobian": K = mean Jacobian over the
    usable samples at (m, t), k = mean(mu_theta) - K mean(x).
    Returns a float64 LinearGaussianPolicy K [M, T, dU, dX], k [M, T, dU], cov [M, T, dU, dU].
    """
    if method not in ("regression", "jacobian"):
        raise ValueError(f"method: expected 'regression' or 'jacobian', got {method!r}")
    if prior not in ("zero", "jacobian"):
        raise ValueError(f"prior: expected 'zero' or 'jacobian', got {prior!r}")
    M, N, T, dX = samples.x.shape
    ok = samples.usable()
    x = _masked(samples.x.to(torch.float64), ok)
    was_training = policy_net.training
    policy_net.eval()
    y = network_outputs(policy_net, x)  # [M, N, T, dU]
    dU = y.shape[-1]
    x_scale = getattr(policy_net, "x_std", None)
    Jbar = None
    if method == "jacobian" or prior == "jacobian":
        pdt = next(policy_net.parameters()).dtype
        J = network_jacobians(policy_net, x.reshape(-1, dX).to(pdt)).reshape(M, N, T, dU, dX)
        w = ok.to(torch.float64)
        Jbar = torch.einsum("mn,mntij->mtij", w / w.sum(1, keepdim=True).clamp_min(1), J)
    policy_net.train(was_training)
    if method == "jacobian":
        w = ok.to(torch.float64)
        wn = w / w.sum(1, keepdim=True).clamp_min(1)
        xbar = torch.einsum("mn,mntd->mtd", wn, x)
        ybar = torch.einsum("mn,mntd->mtd", wn, y)
        K = Jbar
        k = ybar - torch.einsum("mtij,mtj->mti", K, xbar)
    else:
        K, k, _ = fit_linear_gaussian(x, y, ok, prior_strength, K0=Jbar, x_scale=x_scale)
    if cov is None:
        cov = getattr(policy_net, "action_cov", None)
        if cov is None:
            raise ValueError("cov: required when the network has no `action_cov` buffer")
    cov = torch.as_tensor(cov, dtype=torch.float64, device=K.device)
    if cov.shape == (dU, dU):
        cov = cov.expand(M, T, dU, dU)
    elif tuple(cov.shape) != (M, T, dU, dU):
        raise ValueError(f"cov: expected shape [dU, dU] or [M, T, dU, dU] = {[M, T, dU, dU]}, got "
                         f"{list(cov.shape)}")
    return LinearGaussianPolicy(K, k, cov.contiguous())
