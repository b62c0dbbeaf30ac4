"""Batched Gaussian-mixture EM in torch (the dynamics prior's mixture, docs/design.md section 3.12).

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
    docs/performance.md, change 10), ~32 MB on a GPU (fewer launches)."""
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


def _quadratic_features(z: torch.Tensor) -> torch.Tensor:
    """phi(z) = [z_i z_j for i <= j (row-major upper triangle), z, 1]: z [..., D] -> [..., D(D+1)/2 + D + 1].

    A Gaussian's log-density and a cluster's weighted moments are both linear in phi(z), so the
    E-step is one product phi(z) @ coefficients and the M-step one product resp' @ phi(z)
    (docs/performance.md, change 16)."""
    D = z.shape[-1]
    return torch.cat([z[..., i:i + 1] * z[..., i:] for i in range(D)] + [z, torch.ones_like(z[..., :1])], -1)


class _Features:
    """phi of the points z [B, P, D], computed once and kept when it fits in `cache_bytes`, else
    recomputed per chunk of rows at every use (per-condition mixtures at large M)."""

    def __init__(self, z: torch.Tensor, cache_bytes: int = 1 << 28):
        B, P, D = z.shape
        self.z, self.P = z, P
        self.F = D * (D + 1) // 2 + D + 1
        whole = B * P * self.F * z.element_size() <= cache_bytes
        self.step = P if whole else _chunk_rows(z, B * self.F)
        self._cached = _quadratic_features(z) if whole else None

    def chunks(self):
        """(row slice, phi [B, rows, F]) pairs covering the P points in order."""
        if self._cached is not None:
            yield slice(0, self.P), self._cached
            return
        for s in range(0, self.P, self.step):
            yield slice(s, s + self.step), _quadratic_features(self.z[:, s:s + self.step])


def _log_prob_coefficients(log_w: torch.Tensor, means: torch.Tensor, chol: torch.Tensor,
                           prec: torch.Tensor | None = None) -> torch.Tensor:
    """Coefficients c [B, F, K] with phi(z) @ c = log pi_k + log N(z | mu_k, L_k L_k'), from
    log_w [B, K], means [B, K, D], chol [B, K, D, D] (and prec = (L L')^-1 if already known):
    -1/2 (z - mu)' P (z - mu) expanded in z."""
    D = means.shape[-1]
    prec = torch.cholesky_inverse(chol) if prec is None else prec  # [B, K, D, D]
    b = (prec @ means.unsqueeze(-1)).squeeze(-1)  # P mu
    half_logdet = torch.diagonal(chol, dim1=-2, dim2=-1).log().sum(-1)
    const = log_w - half_logdet - 0.5 * D * math.log(2 * math.pi) - 0.5 * (b * means).sum(-1)
    iu, ju = torch.triu_indices(D, D, device=means.device)
    twice_off = torch.where(iu == ju, 0.5, 1.0).to(means.dtype)  # z_i z_j appears twice when i != j
    quad = -prec[..., iu, ju] * twice_off
    return torch.cat([quad, b, const[..., None]], -1).mT


# exp() of arguments below about -708 (results subnormal or zero) takes libm's slow path, 10-20x
# slower than a normal one; in EM most log-responsibilities are far below it (80 % at P = 10k,
# K = 20): they are cut at -700 (e^-700 = 1e-304, far below any sum they enter)
_EXP_FLOOR = -700.0


def _logsumexp(lp: torch.Tensor) -> torch.Tensor:
    """logsumexp over the last dim with terms below e^-700 of the largest raised to it (the sum
    of at most K of them moves the result by less than 1e-300 relative; a row of -inf stays -inf)."""
    top = lp.amax(-1, keepdim=True)
    return torch.logsumexp(torch.maximum(lp, top + _EXP_FLOOR), dim=-1)


def _responsibilities(lp: torch.Tensor, lse: torch.Tensor) -> torch.Tensor:
    """exp(lp - lse), exactly 0 where that is below e^-700 (instead of a subnormal or 0); NaN stays NaN."""
    d = lp - lse[..., None]
    return torch.where(d < _EXP_FLOOR, torch.zeros((), dtype=d.dtype), torch.exp(d.clamp_min(_EXP_FLOOR)))


def _component_log_prob(z, log_w: torch.Tensor, means: torch.Tensor, chol: torch.Tensor,
                        prec: torch.Tensor | None = None) -> torch.Tensor:
    """z [B, Q, D] points (or their `_Features`), log_w [B, K], means [B, K, D], chol [B, K, D, D]
    (prec: its inverse, if known) -> log pi_k + log N(z | mu_k, Sigma_k), [B, Q, K]."""
    feats = z if isinstance(z, _Features) else _Features(z, cache_bytes=0)
    coef = _log_prob_coefficients(log_w, means, chol, prec)
    return torch.cat([phi @ coef for _, phi in feats.chunks()], dim=1)


def _m_step(feats: _Features, wr: torch.Tensor, psi: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """MAP update. feats: phi of the points z [B, P, D]; wr [B, P, K] (weight x responsibility),
    psi [B] -> weights, means, covs. resp' phi gives every cluster's weight, first and (upper
    triangle of the) second moments at once."""
    D = feats.z.shape[-1]
    acc = sum(wr[:, rows].mT @ phi for rows, phi in feats.chunks())  # [B, K, F]
    n_tri = D * (D + 1) // 2
    nk = acc[..., -1]  # [B, K]
    wtot = nk.sum(-1, keepdim=True)
    nk_safe = nk.clamp_min(1e-10 * wtot)  # an empty cluster gets weight 0 and a wide, SPD shape
    means = acc[..., n_tri:n_tri + D] / nk_safe[..., None]
    iu, ju = torch.triu_indices(D, D, device=wr.device)
    second = acc.new_empty(*acc.shape[:-1], D, D)
    second[..., iu, ju] = acc[..., :n_tri]
    second[..., ju, iu] = acc[..., :n_tri]
    scatter = second - nk[..., None, None] * means[..., :, None] * means[..., None, :]
    eye = torch.eye(D, dtype=wr.dtype, device=wr.device)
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
    feats = _Features(zs)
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
        pi, mu, cov = _m_step(feats, w[..., None] * hard, psi)

    hist = []
    wsum = w.sum(-1)
    for it in range(iters + 1):
        chol = safe_cholesky(cov)
        prec = torch.cholesky_inverse(chol)
        lp = _component_log_prob(feats, pi.log(), mu, chol, prec)
        lse = _logsumexp(lp)
        prec_tr = prec.diagonal(dim1=-2, dim2=-1).sum((-1, -2))  # sum_k tr
        obj = ((w * lse).sum(-1) - 0.5 * psi * prec_tr) / wsum
        hist.append(obj)
        if it == iters or (it > 0 and bool(((obj - hist[-2]) < tol * obj.abs().clamp_min(1.0)).all())):
            break
        resp = _responsibilities(lp, lse)
        pi, mu, cov = _m_step(feats, w[..., None] * resp, psi)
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
