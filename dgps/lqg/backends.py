"""Where the LQG core's accelerated pieces are picked: one small interface each, a torch
reference and a Warp implementation beside it (docs/design.md, "Reference and acceleration").

    piece           interface                      reference ("torch")               accelerated ("warp")
    dual sweep      dgps.lqg.sweep.SweepBackend    dgps.lqg.sweep.TorchSweep         dgps.lqg.fused.WarpSweep
    expected cost   ExpectedCost (below)           forward.laplace_expected_cost     fused.warp_expected_cost

The reference modules (backward.py, forward.py, kl.py, sweep.py) import no kernel; only this
module and fused.py know that Warp exists. backend "auto" picks "warp" where it runs (float64 on
the CPU or CUDA, warp-lang installed), else "torch".
"""
from __future__ import annotations

from typing import Protocol

import torch

from dgps.lqg.types import LinearGaussianDynamics, QuadraticCost

__all__ = ["BACKENDS", "ExpectedCost", "resolve_backend", "sweep_backend", "expected_cost_backend",
           "policy_expected_cost"]

BACKENDS = ("auto", "warp", "torch")


class ExpectedCost(Protocol):
    """Laplace expected cost [M] of the TVLG policies (K [M, T, dU, dX], k [M, T, dU],
    cov [M, T, dU, dU]) under dynamics `dyn` [M] with the quadratic cost `cost` [M]."""

    def __call__(self, K: torch.Tensor, k: torch.Tensor, cov: torch.Tensor,
                 dyn: LinearGaussianDynamics, cost: QuadraticCost) -> torch.Tensor: ...


def resolve_backend(backend: str, like: torch.Tensor) -> str:
    """"torch" or "warp" for a backend name of BACKENDS and tensors like `like` (ValueError
    naming `backend` for an unknown name, or "warp" where the kernels cannot run)."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected 'auto', 'warp' or 'torch', got {backend!r}")
    from dgps.lqg.fused import available

    ok = available(like.device, like.dtype)
    if backend == "warp" and not ok:
        raise ValueError(f"backend: 'warp' needs float64 on cpu or cuda, got {like.dtype} on "
                         f"{like.device}")
    return "warp" if (backend == "warp" or (backend == "auto" and ok)) else "torch"


def sweep_backend(name: str):
    """The SweepBackend class of a resolved name ("torch" or "warp"); built from a problem."""
    if name == "torch":
        from dgps.lqg.sweep import TorchSweep

        return TorchSweep
    if name == "warp":
        from dgps.lqg.fused import WarpSweep

        return WarpSweep
    raise ValueError(f"backend: expected 'warp' or 'torch', got {name!r}")


def expected_cost_backend(name: str) -> ExpectedCost:
    """The ExpectedCost of a resolved name ("torch" or "warp")."""
    if name == "torch":
        from dgps.lqg.forward import laplace_expected_cost

        return laplace_expected_cost
    if name == "warp":
        from dgps.lqg.fused import warp_expected_cost

        return warp_expected_cost
    raise ValueError(f"backend: expected 'warp' or 'torch', got {name!r}")


def policy_expected_cost(K: torch.Tensor, k: torch.Tensor, cov: torch.Tensor,
                         dyn: LinearGaussianDynamics, cost: QuadraticCost, backend: str = "auto"
                         ) -> torch.Tensor:
    """Laplace expected cost [M] of the policies (K [M, T, dU, dX], k, cov) under `dyn`, on
    `backend` ("warp": the kernel, float64 only; "torch": the reference; "auto": warp where
    available). Both give the same numbers to rounding; non-finite inputs give non-finite
    costs on both."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected 'auto', 'warp' or 'torch', got {backend!r}")
    if backend == "warp" and K.dtype != torch.float64:
        raise ValueError(f"backend: 'warp' needs float64, got {K.dtype}")
    return expected_cost_backend(resolve_backend(backend, K))(K, k, cov, dyn, cost)
