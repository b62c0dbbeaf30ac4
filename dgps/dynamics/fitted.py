"""Linear-Gaussian dynamics fitted from samples (`dynamics=fitted`, Algorithm 1 step 4).

Per time step t, the joint Gaussian of the tuple z_t = [x_t; u_t; x_{t+1}] (D = 2 dX + dU) is the
normal-inverse-Wishart posterior whose prior comes from a Gaussian mixture over tuples of recent
iterations; conditioning on [x_t; u_t] gives x_{t+1} ~ N(F_t [x_t; u_t] + f_t, W_t).

Posterior used (prior strength s, N valid samples at (m, t), sample mean zbar, biased sample
covariance S, prior mean/covariance mu0/Phi moment-matched from the mixture):
    mean  = zbar   (the prior only shapes the covariance, so f_t passes through the sample mean)
    Sigma = (s Phi + N S + (N s / (N + s)) (zbar - mu0)(zbar - mu0)') / (N + s)
i.e. the NIW posterior scatter with pseudo-counts m = n0 = s. Sigma is SPD for any N >= 0 because
Phi is. The last step T-1 has no successor state; its F, f, W repeat step T-2 (unused by the
forward pass).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from dgps.config import compose
from dgps.dynamics.gmm import GMM, fit_gmm, moment_match, safe_cholesky
from dgps.lqg import LinearGaussianDynamics
from dgps.task.sampling import SampleBatch

# elements of one [m, S, D, D] temporary of the posterior (64 MB in float64): conditions per block
_POSTERIOR_BLOCK_ELEMS = 1 << 23

__all__ = ["FittedDynamicsConfig", "fitted_config", "FittedDynamics", "condition_gaussian", "niw_joint_posterior",
           "fit_initial_state", "transition_tuples"]


@dataclass
class FittedDynamicsConfig:
    """Hyperparameters of the fitted dynamics (Hydra group `dynamics=fitted`).

    n_clusters: mixture size K (reduced to keep >= min_samples_per_cluster tuples per cluster);
    max_buffer_samples: trajectories per condition kept in the prior's buffer (oldest dropped;
    the newest batch is always kept whole); em_iters / em_tol: EM cap and relative tolerance on
    the per-point objective;
    gmm_reg: EM covariance floor (standardized units); strength: NIW pseudo-count s;
    reg: added to the [x; u] block before conditioning and to W (absolute);
    x0_var_floor: added to the initial-state covariance; max_gmm_points: EM on an evenly strided
    subset of the buffer when larger (None: all); per_condition_prior: one mixture per condition
    (batched) instead of one shared by all; seed: k-means++ seeding; dtype: fit precision.
    """

    # conf/'s dynamics.{n_clusters, max_buffer_samples, em_iters, prior_strength, cov_floor}: no
    # defaults here (`fitted_config` takes them from a DynamicsConfig or conf/)
    n_clusters: int
    max_buffer_samples: int
    em_iters: int
    strength: float
    reg: float
    em_tol: float = 1e-4
    min_samples_per_cluster: int = 40
    gmm_reg: float = 1e-6
    x0_var_floor: float = 1e-6
    max_gmm_points: int | None = 10000
    per_condition_prior: bool = False
    seed: int = 0
    dtype: str = "float64"  # a string so OmegaConf/Hydra structured configs accept it

    def __post_init__(self) -> None:
        for name in ("n_clusters", "max_buffer_samples", "em_iters", "min_samples_per_cluster"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: must be >= 1, got {getattr(self, name)}")
        for name in ("strength", "reg", "gmm_reg", "x0_var_floor", "em_tol"):
            if float(getattr(self, name)) < 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        if self.max_gmm_points is not None and self.max_gmm_points < 1:
            raise ValueError(f"max_gmm_points: must be >= 1 or None, got {self.max_gmm_points}")
        if self.dtype not in ("float64", "float32"):
            raise ValueError(f"dtype: expected 'float64' or 'float32', got {self.dtype!r}")

    @property
    def torch_dtype(self) -> torch.dtype:
        return getattr(torch, self.dtype)


def fitted_config(dynamics: Any = None, seed: int = 0, **overrides: Any) -> FittedDynamicsConfig:
    """The fitted model's hyperparameters from a `dgps.config.DynamicsConfig` (None: conf/'s
    dynamics section), with `overrides` (any `FittedDynamicsConfig` field) on top."""
    d = dynamics if dynamics is not None else compose(check_task=False).dynamics
    kw = dict(n_clusters=d.n_clusters, max_buffer_samples=d.max_buffer_samples, em_iters=d.em_iters,
              strength=d.prior_strength, reg=d.cov_floor, seed=seed)
    return FittedDynamicsConfig(**{**kw, **overrides})


def transition_tuples(samples: SampleBatch, dtype: torch.dtype = torch.float64
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """z [M, N, T-1, 2 dX + dU] = [x_t; u_t; x_{t+1}] and usable [M, N] (unusable rows zeroed)."""
    x = samples.x.to(dtype)
    u = samples.u.to(dtype)
    z = torch.cat([x[:, :, :-1], u[:, :, :-1], x[:, :, 1:]], dim=-1)
    ok = samples.usable()
    z = torch.where(ok[:, :, None, None], z, torch.zeros((), dtype=dtype, device=z.device))
    return z, ok


def niw_joint_posterior(z: torch.Tensor, w: torch.Tensor, mu0: torch.Tensor, phi: torch.Tensor,
                        strength: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Joint Gaussian of tuples from N weighted samples and a prior (formula in the module doc).

    z [M, N, S, D] (S time steps), w [M, N] in {0, 1}, mu0 [M, S, D], phi [M, S, D, D]
    -> mean [M, S, D], Sigma [M, S, D, D]. A condition with no valid sample gets (mu0, phi).
    """
    n = w.sum(1)  # [M]
    wn = w / n.clamp_min(1)[:, None]
    zbar = torch.einsum("mn,mnsd->msd", wn, z)
    dz = z - zbar[:, None]
    emp = torch.einsum("mn,mnsd,mnse->msde", wn, dz, dz)  # biased sample covariance
    s = float(strength)
    nn = n[:, None, None, None]
    d = zbar - mu0
    shrink = (nn * s / (nn + s).clamp_min(1e-300))
    sigma = (s * phi + nn * emp + shrink * d[..., :, None] * d[..., None, :]) / (nn + s).clamp_min(1e-300)
    sigma = 0.5 * (sigma + sigma.mT)
    none = (n == 0)[:, None, None]
    mean = torch.where(none, mu0, zbar)
    sigma = torch.where(none[..., None], phi, sigma)
    return mean, sigma


def condition_gaussian(mean: torch.Tensor, sigma: torch.Tensor, d_in: int, reg: float
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Condition N(mean, sigma) over [a; b] (a the first d_in dims) on a: b | a ~ N(F a + f, W).

    mean [..., D], sigma [..., D, D] -> F [..., D-d_in, d_in], f [..., D-d_in], W [..., D-d_in, D-d_in].
    `reg` I is added to the a-block before solving and to W (keeps W SPD in floating point).
    """
    eye_a = torch.eye(d_in, dtype=sigma.dtype, device=sigma.device)
    saa = sigma[..., :d_in, :d_in] + reg * eye_a
    sab = sigma[..., :d_in, d_in:]
    sbb = sigma[..., d_in:, d_in:]
    chol = safe_cholesky(saa)
    F = torch.cholesky_solve(sab, chol).mT
    f = mean[..., d_in:] - torch.einsum("...ij,...j->...i", F, mean[..., :d_in])
    W = sbb - F @ sab
    W = 0.5 * (W + W.mT) + reg * torch.eye(W.shape[-1], dtype=W.dtype, device=W.device)
    return F, f, W


def fit_initial_state(x0: torch.Tensor, valid: torch.Tensor, var_floor: float
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """x0 [M, N, dX], valid [M, N] -> mean [M, dX], cov [M, dX, dX] = biased sample cov + floor I.

    SPD for any N >= 1 when var_floor > 0; a condition with no valid sample gets mean 0.
    """
    w = valid.to(x0.dtype)
    wn = w / w.sum(1, keepdim=True).clamp_min(1)
    x0 = torch.where(valid[..., None], x0, torch.zeros((), dtype=x0.dtype, device=x0.device))
    mean = torch.einsum("mn,mnd->md", wn, x0)
    d = x0 - mean[:, None]
    cov = torch.einsum("mn,mnd,mne->mde", wn, d, d)
    cov = 0.5 * (cov + cov.mT) + var_floor * torch.eye(x0.shape[-1], dtype=x0.dtype, device=x0.device)
    return mean, cov


class FittedDynamics:
    """Sample-fitted dynamics with a mixture prior; state = tuple buffer + last mixture (warm start).

    `update(samples) -> LinearGaussianDynamics` [M, T, ...] in `config.dtype` on the samples' device.
    After a call, `info` holds {'n_valid' [M], 'em_history' [B, n_iter], 'n_clusters', 'buffer_size'}.
    """

    def __init__(self, config: FittedDynamicsConfig | None = None):
        self.config = config or fitted_config()
        self._buf_z: list[torch.Tensor] = []  # each [M, N_i, T-1, D]
        self._buf_ok: list[torch.Tensor] = []  # each [M, N_i]
        self.gmm: GMM | None = None
        self.n_updates = 0
        self.info: dict[str, Any] = {}

    # buffer ---------------------------------------------------------------------------------
    def _push(self, z: torch.Tensor, ok: torch.Tensor) -> None:
        if self._buf_z and (self._buf_z[0].shape[0], *self._buf_z[0].shape[2:]) != (z.shape[0], *z.shape[2:]):
            raise ValueError(f"samples: shape [M, T-1, D] = {[z.shape[0], *z.shape[2:]]} differs from "
                             f"the buffer's {[self._buf_z[0].shape[0], *self._buf_z[0].shape[2:]]}")
        self._buf_z.append(z)
        self._buf_ok.append(ok)
        while len(self._buf_z) > 1 and sum(b.shape[1] for b in self._buf_z) > self.config.max_buffer_samples:
            self._buf_z.pop(0)
            self._buf_ok.pop(0)

    def _buffer_points(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Mixture training set: points [B, P, D], weights [B, P] (B = 1 shared or M)."""
        z = torch.cat(self._buf_z, 1)  # [M, Nb, T-1, D]
        ok = torch.cat(self._buf_ok, 1)
        M, Nb, S, D = z.shape
        w = ok[:, :, None].expand(M, Nb, S).to(z.dtype)
        if self.config.per_condition_prior:
            pts, wts = z.reshape(M, Nb * S, D), w.reshape(M, Nb * S)
        else:
            pts, wts = z.reshape(1, -1, D), w.reshape(1, -1)
        cap = self.config.max_gmm_points
        if cap is not None and pts.shape[1] > cap:
            # evenly strided subset: deterministic and spread over samples and time
            idx = torch.linspace(0, pts.shape[1] - 1, cap, device=pts.device).round().long()
            pts, wts = pts[:, idx], wts[:, idx]
        return pts, wts

    # fit ------------------------------------------------------------------------------------
    def _fit_prior(self) -> GMM:
        cfg = self.config
        pts, wts = self._buffer_points()
        n_pts = int(wts.sum(-1).min().item())
        K = max(1, min(cfg.n_clusters, n_pts // cfg.min_samples_per_cluster))
        init = self.gmm if (self.gmm is not None and self.gmm.B == pts.shape[0]
                            and self.gmm.K == K and self.gmm.D == pts.shape[2]) else None
        gen = torch.Generator(device="cpu").manual_seed(int(cfg.seed) * 1_000_003 + self.n_updates)
        gmm, hist = fit_gmm(pts, wts, n_clusters=K, iters=cfg.em_iters, tol=cfg.em_tol,
                            reg=cfg.gmm_reg, init=init, generator=gen)
        self.info.update(em_history=hist, n_clusters=K, buffer_size=pts.shape[1])
        return gmm

    def update(self, samples: SampleBatch) -> LinearGaussianDynamics:
        """Add the batch's tuples to the buffer, refit the mixture (warm), fit [M, T] dynamics.

        samples: x [M, N, T, dX], u [M, N, T, dU] with T >= 2; unusable samples are ignored.
        """
        cfg = self.config
        if samples.T < 2:
            raise ValueError(f"samples: need T >= 2 time steps to fit transitions, got T = {samples.T}")
        dX, dU = samples.dX, samples.dU
        z, ok = transition_tuples(samples, cfg.torch_dtype)
        self.info = {"n_valid": ok.sum(1)}
        if not bool(ok.any()):
            raise ValueError("samples: no usable sample in any condition")
        self._push(z, ok)
        self.gmm = self._fit_prior()
        self.n_updates += 1
        M, N, S, D = z.shape
        w = ok.to(z.dtype)
        # the per-(m, t) posterior in blocks of conditions: its [m, S, D, D] temporaries would
        # take ~20 GB at M = 1024 in one piece
        block = max(1, _POSTERIOR_BLOCK_ELEMS // max(1, S * D * D))
        parts = [self._posterior_dynamics(z[m0:m0 + block], w[m0:m0 + block], ok[m0:m0 + block],
                                          slice(m0, m0 + block), dX + dU)
                 for m0 in range(0, M, block)]
        F, f, W = (torch.cat(t, 0) for t in zip(*parts))
        # step T-1 has no successor: repeat the last fitted step (unused by the forward pass)
        F = torch.cat([F, F[:, -1:]], 1)
        f = torch.cat([f, f[:, -1:]], 1)
        W = torch.cat([W, W[:, -1:]], 1)
        x0_mean, x0_cov = fit_initial_state(samples.x[:, :, 0].to(cfg.torch_dtype), ok, cfg.x0_var_floor)
        return LinearGaussianDynamics(F, f, W, x0_mean, x0_cov, dtype=cfg.torch_dtype)

    def _posterior_dynamics(self, z: torch.Tensor, w: torch.Tensor, ok: torch.Tensor, rows: slice,
                            d_in: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """F, f, W [m, S, ...] of a block of m conditions (z [m, N, S, D], w, ok [m, N]; `rows`
        their place in the mixture's condition axis when there is one mixture per condition)."""
        cfg = self.config
        M, N, S, D = z.shape
        gmm = self.gmm
        if cfg.per_condition_prior:
            gmm = GMM(gmm.weights[rows], gmm.means[rows], gmm.covs[rows])
            resp = gmm.responsibilities(z.reshape(M, N * S, D)).reshape(M, N, S, -1)
        else:
            resp = gmm.responsibilities(z.reshape(1, M * N * S, D)).reshape(M, N, S, -1)
        # prior of (m, t): the mixture reweighted by the mean responsibility of its valid tuples;
        # a condition with no valid sample falls back to the mixture weights
        probs = torch.einsum("mn,mnsk->msk", w / w.sum(1, keepdim=True).clamp_min(1), resp)
        none = ~ok.any(1)
        if bool(none.any()):
            base = gmm.weights if cfg.per_condition_prior else gmm.weights.expand(M, -1)
            probs = torch.where(none[:, None, None], base[:, None, :].expand_as(probs), probs)
        if cfg.per_condition_prior:
            mu0, phi = moment_match(gmm, probs)
        else:
            mu0, phi = moment_match(gmm, probs.reshape(1, M * S, -1))
            mu0, phi = mu0.reshape(M, S, D), phi.reshape(M, S, D, D)
        mean, sigma = niw_joint_posterior(z, w, mu0, phi, cfg.strength)
        return condition_gaussian(mean, sigma, d_in, cfg.reg)

    # checkpoints ----------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        g = self.gmm
        return {"buffer_z": list(self._buf_z), "buffer_ok": list(self._buf_ok),
                "gmm": None if g is None else {"weights": g.weights, "means": g.means, "covs": g.covs},
                "n_updates": self.n_updates}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._buf_z = list(state["buffer_z"])
        self._buf_ok = list(state["buffer_ok"])
        g = state["gmm"]
        self.gmm = None if g is None else GMM(g["weights"], g["means"], g["covs"])
        self.n_updates = int(state["n_updates"])
