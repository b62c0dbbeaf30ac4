"""Batched Gaussian-mixture EM in torch (the dynamics prior's mixture, DESIGN.md section 3).

B independent mixtures are fitted at once to weighted point sets z [B, P, D] (weight 0 pads a
set). The M-step is the MAP update under the covariance prior p(Sigma_k) ~ exp(-0.5 tr(Psi
Sigma_k^-1)) with Psi = reg * (W / K) I in standardized coordinates (W = total weight): a
covariance floor of about `reg` for a cluster of average size that keeps every component SPD.
Because that M-step is an exact maximizer, EM never decreases the tracked objective (the
penalized log-likelihood per unit weight); the test checks this.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["GMM", "fit_gmm", "kmeanspp_init", "moment_match", "safe_cholesky"]


def _chunk_rows(z: torch.Tensor, per_row: int) -> int:
    """Rows per chunk of the E- and M-step's [B, chunk, K, D] temporaries: ~2 MB in float64 on
    the CPU (cache-sized chunks ran 2-5x faster than one large product on the 2-core machine,
    bench/NOTES.md change 10), ~32 MB on a GPU (fewer launches)."""
    elems = (1 << 18) if z.device.type == "cpu" else (1 << 22)
    return max(1, elems // max(1, per_row))


def safe_cholesky(a: torch.Tensor, tries: int = 6) -> torch.Tensor:
    """Lower Cholesky factor of SPD matrices a [..., D, D]; an element that fails in floating point is
    retried with jitter 1e-10, 1e-8, ... times its mean diagonal (per element, no exception while a
    retry succeeds)."""
    chol, info = torch.linalg.cholesky_ex(a)
    if not bool((info != 0).any()):
        return chol
    eye = torch.eye(a.shape[-1], dtype=a.dtype, device=a.device)
    scale = a.diagonal(dim1=-2, dim2=-1).abs().mean(-1).clamp_min(1e-300)[..., None, None]
    jit = 1e-10
    for _ in range(tries):
        bad = (info != 0)[..., None, None]
        c2, i2 = torch.linalg.cholesky_ex(a + jit * scale * eye)
        chol = torch.where(bad, c2, chol)
        info = torch.where(info != 0, i2, info)
        if not bool((info != 0).any()):
            return chol
        jit *= 100.0
    return torch.linalg.cholesky(a + jit * scale * eye)  # still failing: not SPD at all; raise


@dataclass
class GMM:
    """B mixtures of K Gaussians over D dims: weights [B, K] (sum 1), means [B, K, D], covs [B, K, D, D]."""

    weights: torch.Tensor
    means: torch.Tensor
    covs: torch.Tensor

    @property
    def B(self) -> int:
        return self.means.shape[0]

    @property
    def K(self) -> int:
        return self.means.shape[1]

    @property
    def D(self) -> int:
        return self.means.shape[2]

    def component_log_prob(self, z: torch.Tensor) -> torch.Tensor:
        """z [B, Q, D] -> log pi_k + log N(z | mu_k, Sigma_k), [B, Q, K]."""
        return _component_log_prob(z, self.weights.log(), self.means, safe_cholesky(self.covs))

    def responsibilities(self, z: torch.Tensor) -> torch.Tensor:
        """z [B, Q, D] -> posterior cluster probabilities [B, Q, K] (log-sum-exp normalized)."""
        lp = self.component_log_prob(z)
        return torch.softmax(lp, dim=-1)

    def log_likelihood(self, z: torch.Tensor, w: torch.Tensor | None = None) -> torch.Tensor:
        """Weighted mean log-density of z [B, Q, D] (weights w [B, Q]) -> [B]."""
        ll = torch.logsumexp(self.component_log_prob(z), dim=-1)
        w = torch.ones_like(ll) if w is None else w.to(ll)
        return (w * ll).sum(-1) / w.sum(-1).clamp_min(1e-300)

    def to(self, device=None, dtype=None) -> "GMM":
        return GMM(*(t.to(device=device, dtype=dtype) for t in (self.weights, self.means, self.covs)))


def _component_log_prob(z: torch.Tensor, log_w: torch.Tensor, means: torch.Tensor,
                        chol: torch.Tensor) -> torch.Tensor:
    """[B, Q, D] points, log_w [B, K], means [B, K, D], chol [B, K, D, D] -> [B, Q, K]."""
    B, Q, D = z.shape
    K = means.shape[1]
    inv_l = torch.linalg.solve_triangular(
        chol, torch.eye(D, dtype=z.dtype, device=z.device).expand_as(chol), upper=False)
    a_mu = (inv_l @ means.unsqueeze(-1)).squeeze(-1)  # L^-1 mu  [B, K, D]
    half_logdet = torch.diagonal(chol, dim1=-2, dim2=-1).log().sum(-1)  # [B, K]
    const = log_w - half_logdet - 0.5 * D * math.log(2 * math.pi)
    # all K whitenings in one matrix product: column block k of Wt is (L_k^-1)'
    Wt = inv_l.mT.permute(0, 2, 1, 3).reshape(B, D, K * D)
    out = []
    step = _chunk_rows(z, B * K * D)
    for s in range(0, Q, step):
        y = (z[:, s:s + step] @ Wt).view(B, -1, K, D) - a_mu[:, None]
        out.append(const[:, None] - 0.5 * y.square().sum(-1))
    return torch.cat(out, dim=1)


def _m_step(z: torch.Tensor, wr: torch.Tensor, psi: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """MAP update. z [B, P, D], wr [B, P, K] (weight x responsibility), psi [B] -> weights, means, covs."""
    nk = wr.sum(1)  # [B, K]
    wtot = nk.sum(-1, keepdim=True)
    nk_safe = nk.clamp_min(1e-10 * wtot)  # an empty cluster gets weight 0 and a wide, SPD shape
    means = torch.einsum("bpk,bpd->bkd", wr, z) / nk_safe[..., None]
    B, P, D = z.shape
    step = _chunk_rows(z, B * wr.shape[-1] * D)
    second = sum(torch.einsum("bpk,bpd,bpe->bkde", wr[:, s:s + step], z[:, s:s + step], z[:, s:s + step])
                 for s in range(0, P, step))
    scatter = second - nk[..., None, None] * means[..., :, None] * means[..., None, :]
    eye = torch.eye(z.shape[-1], dtype=z.dtype, device=z.device)
    covs = (scatter + psi[:, None, None, None] * eye) / nk_safe[..., None, None]
    covs = 0.5 * (covs + covs.mT)
    return nk / wtot, means, covs


def kmeanspp_init(z: torch.Tensor, w: torch.Tensor, K: int,
                  generator: torch.Generator | None = None) -> torch.Tensor:
    """k-means++ seeding (weighted D^2 sampling), deterministic given `generator`.

    z [B, P, D], w [B, P] >= 0 -> centers [B, K, D]. Sampling runs on the generator's device.
    """
    B, P, D = z.shape
    gdev = generator.device if generator is not None else torch.device("cpu")
    ar = torch.arange(B, device=z.device)
    idx = torch.multinomial(w.to(gdev, torch.float64), 1, generator=generator).to(z.device).reshape(B)
    centers = [z[ar, idx]]
    d2 = ((z - centers[0][:, None]) ** 2).sum(-1)
    for _ in range(1, K):
        p = (w * d2).to(gdev, torch.float64)
        # all remaining mass zero (duplicate points): fall back to the weights
        p = torch.where(p.sum(-1, keepdim=True) > 0, p, w.to(gdev, torch.float64))
        idx = torch.multinomial(p, 1, generator=generator).to(z.device).reshape(B)
        c = z[ar, idx]
        centers.append(c)
        d2 = torch.minimum(d2, ((z - c[:, None]) ** 2).sum(-1))
    return torch.stack(centers, 1)


def _standardize(z: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted per-set, per-dim offset and scale [B, D] (scale floored so constant dims stay finite)."""
    wn = w / w.sum(-1, keepdim=True).clamp_min(1e-300)
    off = torch.einsum("bp,bpd->bd", wn, z)
    var = torch.einsum("bp,bpd->bd", wn, (z - off[:, None]) ** 2)
    scale = var.sqrt()
    scale = torch.maximum(scale, 1e-6 * scale.amax(-1, keepdim=True).clamp_min(1e-12))
    return off, scale


def fit_gmm(z: torch.Tensor, w: torch.Tensor | None = None, *, n_clusters: int = 20, iters: int = 100,
            tol: float = 1e-4, reg: float = 1e-6, init: GMM | None = None,
            generator: torch.Generator | None = None) -> tuple[GMM, torch.Tensor]:
    """Fit B mixtures by EM.

    z [B, P, D] points; w [B, P] nonnegative weights (default 1; 0 excludes a point);
    n_clusters K; at most `iters` EM iterations, stopping once every set's objective rose by
    less than `tol * max(1, |objective|)` in one iteration (relative tolerance); `reg` the covariance floor in
    standardized units; `init` a previous GMM with the same B, K, D (warm start), else k-means++
    seeding from `generator`.
    Returns (gmm in the original coordinates, history [B, n_evaluated] of the penalized
    log-likelihood per unit weight, in standardized coordinates, evaluated before each M-step
    and once at the end).
    """
    if z.dim() != 3:
        raise ValueError(f"z: expected shape [B, P, D], got {list(z.shape)}")
    B, P, D = z.shape
    w = torch.ones(B, P, dtype=z.dtype, device=z.device) if w is None else w.to(z)
    if tuple(w.shape) != (B, P) or bool((w < 0).any()):
        raise ValueError(f"w: expected nonnegative weights of shape [B, P] = [{B}, {P}]")
    if bool((w.sum(-1) <= 0).any()):
        raise ValueError("w: every set needs positive total weight")
    if n_clusters < 1 or iters < 1:
        raise ValueError(f"n_clusters, iters: must be >= 1, got {n_clusters}, {iters}")
    K = n_clusters
    off, scale = _standardize(z, w)
    zs = (z - off[:, None]) / scale[:, None]
    psi = reg * w.sum(-1) / K

    if init is not None:
        if (init.B, init.K, init.D) != (B, K, D):
            raise ValueError(f"init: expected a GMM with (B, K, D) = {(B, K, D)}, got "
                             f"{(init.B, init.K, init.D)}")
        init = init.to(z.device, z.dtype)
        pi = init.weights
        mu = (init.means - off[:, None]) / scale[:, None]
        cov = init.covs / (scale[:, None, :, None] * scale[:, None, None, :])
    else:
        centers = kmeanspp_init(zs, w, K, generator)
        d2 = ((zs[:, :, None] - centers[:, None]) ** 2).sum(-1)  # [B, P, K]
        hard = torch.nn.functional.one_hot(d2.argmin(-1), K).to(z.dtype)
        pi, mu, cov = _m_step(zs, w[..., None] * hard, psi)

    hist = []
    wsum = w.sum(-1)
    for it in range(iters + 1):
        chol = safe_cholesky(cov)
        lp = _component_log_prob(zs, pi.log(), mu, chol)
        lse = torch.logsumexp(lp, dim=-1)
        prec_tr = torch.cholesky_inverse(chol).diagonal(dim1=-2, dim2=-1).sum((-1, -2))  # sum_k tr
        obj = ((w * lse).sum(-1) - 0.5 * psi * prec_tr) / wsum
        hist.append(obj)
        if it == iters or (it > 0 and bool(((obj - hist[-2]) < tol * obj.abs().clamp_min(1.0)).all())):
            break
        resp = torch.exp(lp - lse[..., None])
        pi, mu, cov = _m_step(zs, w[..., None] * resp, psi)
    gmm = GMM(pi, mu * scale[:, None] + off[:, None],
              cov * scale[:, None, :, None] * scale[:, None, None, :])
    return gmm, torch.stack(hist, -1)


def moment_match(gmm: GMM, probs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Single Gaussian matching the mixture reweighted by `probs`.

    probs [B, *S, K] (rows sum to 1) -> mu0 [B, *S, D], Phi [B, *S, D, D] with
    mu0 = sum_k p_k mu_k, Phi = sum_k p_k (Sigma_k + (mu_k - mu0)(mu_k - mu0)').
    """
    B, K, D = gmm.means.shape
    S = probs.shape[1:-1]
    p = probs.reshape(B, -1, K)
    mu0 = torch.einsum("bsk,bkd->bsd", p, gmm.means)
    dm = gmm.means[:, None] - mu0[:, :, None]  # [B, S, K, D]; centred first to avoid cancellation
    phi = torch.einsum("bsk,bkde->bsde", p, gmm.covs) + torch.einsum("bsk,bskd,bske->bsde", p, dm, dm)
    phi = 0.5 * (phi + phi.mT)
    return mu0.reshape(B, *S, D), phi.reshape(B, *S, D, D)
