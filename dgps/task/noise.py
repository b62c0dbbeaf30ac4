"""Exploration noise that depends only on (seed, iteration, condition, sample).

Every variant (MDGPS, B-MDGPS, D-MDGPS, ...) draws the same standard-normal sequences, so their
samples differ only through their controllers. Noise is smoothed along time with a Gaussian filter
and renormalized to unit variance per dimension, as in GPS (`task.noise_var_scale` s != 1 then
multiplies it by sqrt(s)). `renormalize=True` (`task.noise_renormalize`) is the authors' variant
instead (docs/authors_scenario.md 2.3): smooth, then rescale each trajectory's each dimension to
empirical (population) variance exactly s, with or without smoothing.
"""
from __future__ import annotations

import math

import numpy as np
import torch


def noise_seed(seed: int, iteration: int, condition: int, sample: int) -> int:
    """A 63-bit seed derived from the four indices only (SeedSequence hashing, no collisions in practice)."""
    for name, v in (("seed", seed), ("iteration", iteration), ("condition", condition), ("sample", sample)):
        if int(v) < 0:
            raise ValueError(f"noise_seed: {name} must be >= 0, got {v}")
    ss = np.random.SeedSequence([int(seed), int(iteration), int(condition), int(sample)])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


def _gaussian_kernel(sigma: float, dtype: torch.dtype) -> torch.Tensor:
    radius = max(1, int(np.ceil(4.0 * sigma)))
    t = torch.arange(-radius, radius + 1, dtype=dtype)
    w = torch.exp(-0.5 * (t / sigma) ** 2)
    return w / w.sum()


def smooth_noise(white: torch.Tensor, sigma: float, renormalize: bool = True) -> torch.Tensor:
    """Smooth white noise along time. white: [..., T, dU] -> [..., T, dU].

    Reflect padding keeps the ends statistically like the middle; renormalizing divides by the
    empirical std per trajectory and dimension so the policy covariance keeps its meaning.
    """
    if sigma <= 0:
        return white
    shape = white.shape
    T, dU = shape[-2], shape[-1]
    x = white.reshape(-1, T, dU).transpose(1, 2).reshape(-1, 1, T)  # [B*dU, 1, T]
    k = _gaussian_kernel(sigma, white.dtype).to(white.device)
    pad = min(k.numel() // 2, T - 1)
    if pad < k.numel() // 2:  # horizon shorter than the kernel: truncate the kernel
        k = k[k.numel() // 2 - pad : k.numel() // 2 + pad + 1]
        k = k / k.sum()
    xp = torch.nn.functional.pad(x, (pad, pad), mode="reflect") if pad > 0 else x
    y = torch.nn.functional.conv1d(xp, k.view(1, 1, -1))
    y = y.reshape(-1, dU, T).transpose(1, 2).reshape(shape)
    if renormalize and T > 1:
        y = y / y.std(dim=-2, keepdim=True).clamp_min(1e-12)
    return y


def renormalize_variance(noise: torch.Tensor, var_scale: float) -> torch.Tensor:
    """noise [..., T, dU] rescaled so that each trajectory's each dimension has empirical variance
    var_scale over time (population variance, ddof 0, as numpy's var): n sqrt(s) / std_t(n).
    The mean over time is not removed (it enters the variance only). Needs T >= 2."""
    if noise.shape[-2] < 2:
        raise ValueError(f"renormalize_variance: needs T >= 2 steps, got T = {noise.shape[-2]}")
    std = noise.std(dim=-2, keepdim=True, correction=0).clamp_min(1e-12)
    return noise * (math.sqrt(var_scale) / std)


def exploration_noise(
    seed: int,
    iteration: int,
    conditions: list[int] | range,
    n_samples: int,
    horizon: int,
    dU: int,
    smooth_sigma: float = 2.0,
    dtype: torch.dtype = torch.float64,
    var_scale: float = 1.0,
    renormalize: bool = False,
) -> torch.Tensor:
    """Standard-normal (then smoothed) noise [M, N, T, dU] for the given condition indices.

    Generated on the CPU with one generator per (condition, sample), then moved by the caller, so
    the values do not depend on the device or on which other conditions are requested.
    var_scale s > 0, renormalize False: the smoothed unit-variance noise (ddof 1; raw white noise
    at smooth_sigma 0) times sqrt(s), s = 1 leaving it untouched. renormalize True: the smoothed
    noise rescaled per trajectory and dimension to empirical variance exactly s (ddof 0: the
    authors' generate_noise), at any smooth_sigma.
    """
    if not (var_scale > 0 and math.isfinite(var_scale)):
        raise ValueError(f"exploration_noise: var_scale must be finite and > 0, got {var_scale}")
    if n_samples < 1 or horizon < 1 or dU < 1:
        raise ValueError(f"exploration_noise: n_samples, horizon, dU must be >= 1, got {n_samples}, {horizon}, {dU}")
    out = torch.empty(len(conditions), n_samples, horizon, dU, dtype=dtype)
    g = torch.Generator(device="cpu")
    for a, c in enumerate(conditions):
        for j in range(n_samples):
            g.manual_seed(noise_seed(seed, iteration, c, j))
            out[a, j] = torch.randn(horizon, dU, generator=g, dtype=torch.float64).to(dtype)
    if renormalize:
        return renormalize_variance(smooth_noise(out, smooth_sigma, renormalize=False), var_scale)
    out = smooth_noise(out, smooth_sigma)
    return out if var_scale == 1.0 else out * math.sqrt(var_scale)
