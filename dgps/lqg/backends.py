"""Where the LQG core's accelerated pieces are picked: one small interface each, a torch
reference and a Warp implementation beside it (docs/design.md, "Reference and acceleration").

    piece           interface                      reference ("torch")               accelerated ("warp")
    dual sweep      dgps.lqg.sweep.SweepBackend    dgps.lqg.sweep.TorchSweep         dgps.lqg.fused.WarpSweep
                                                                                     (a thread per candidate), or
                                                                                     WarpTilesSweep ("warp_tiles":
                                                                                     a thread block per candidate)
    expected cost   ExpectedCost (below)           forward.laplace_expected_cost     fused.warp_expected_cost

The reference modules (backward.py, forward.py, kl.py, sweep.py) import no kernel; only this
module and fused.py know that Warp exists (fused.py imports Warp itself only when a kernel runs,
and nothing of this module: the dependency goes one way). backend "auto" picks "warp" where it
runs (float64 on the CPU or CUDA, warp-lang installed), else "torch". `laplace_costs` batches the
expected costs of several (policy, dynamics, cost) triples on either.
"""
from __future__ import annotations

from typing import Protocol

import torch

from dgps.lqg.forward import laplace_expected_cost
from dgps.lqg.fused import WarpSweep, WarpTilesSweep, available, warp_expected_cost
from dgps.lqg.sweep import TorchSweep
from dgps.lqg.types import LinearGaussianDynamics, LinearGaussianPolicy, QuadraticCost

__all__ = ["BACKENDS", "ExpectedCost", "resolve_backend", "sweep_backend", "expected_cost_backend",
           "policy_expected_cost", "laplace_costs"]

BACKENDS = ("auto", "warp", "warp_tiles", "torch")


class ExpectedCost(Protocol):
    """Laplace expected cost [M] of the TVLG policies (K [M, T, dU, dX], k [M, T, dU],
    cov [M, T, dU, dU]) under dynamics `dyn` [M] with the quadratic cost `cost` [M]."""

    def __call__(self, K: torch.Tensor, k: torch.Tensor, cov: torch.Tensor,
                 dyn: LinearGaussianDynamics, cost: QuadraticCost) -> torch.Tensor: ...


def resolve_backend(backend: str, like: torch.Tensor) -> str:
    """"torch", "warp" or "warp_tiles" for a backend name of BACKENDS and tensors like `like`
    (ValueError naming `backend` for an unknown name, or a Warp backend where the kernels cannot
    run). "warp_tiles" is a sweep backend only: the expected cost has one Warp kernel."""
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    ok = available(like.device, like.dtype)
    if backend in ("warp", "warp_tiles") and not ok:
        raise ValueError(f"backend: {backend!r} needs float64 on cpu or cuda, got {like.dtype} on "
                         f"{like.device}")
    if backend == "auto":
        return "warp" if ok else "torch"
    return backend


def sweep_backend(name: str):
    """The SweepBackend class of a resolved name ("torch", "warp" or "warp_tiles"); built from a
    problem."""
    if name == "torch":
        return TorchSweep
    if name == "warp":
        return WarpSweep
    if name == "warp_tiles":
        return WarpTilesSweep
    raise ValueError(f"backend: expected 'warp', 'warp_tiles' or 'torch', got {name!r}")


def expected_cost_backend(name: str) -> ExpectedCost:
    """The ExpectedCost of a resolved name ("torch" or "warp")."""
    if name == "torch":
        return laplace_expected_cost
    if name == "warp":
        return warp_expected_cost
    raise ValueError(f"backend: expected 'warp' or 'torch', got {name!r}")


def _expected_cost_name(backend: str, like: torch.Tensor) -> str:
    """`resolve_backend` for the expected cost, which has one Warp kernel: "warp_tiles" (a sweep
    kernel) is refused by name."""
    if backend == "warp_tiles":
        raise ValueError("backend: 'warp_tiles' is a sweep kernel; the expected cost takes 'auto', 'warp' or 'torch'")
    return resolve_backend(backend, like)


def policy_expected_cost(K: torch.Tensor, k: torch.Tensor, cov: torch.Tensor,
                         dyn: LinearGaussianDynamics, cost: QuadraticCost, backend: str = "auto"
                         ) -> torch.Tensor:
    """Laplace expected cost [M] of the policies (K [M, T, dU, dX], k, cov) under `dyn`, on
    `backend` ("warp": the kernel, float64 only; "torch": the reference; "auto": warp where
    available). Both give the same numbers to rounding; non-finite inputs give non-finite
    costs on both."""
    if backend == "warp" and K.dtype != torch.float64:
        raise ValueError(f"backend: 'warp' needs float64, got {K.dtype}")
    return expected_cost_backend(_expected_cost_name(backend, K))(K, k, cov, dyn, cost)


def laplace_costs(*triples: tuple[LinearGaussianPolicy, LinearGaussianDynamics, QuadraticCost], block: int = 64,
                  backend: str = "auto") -> list[torch.Tensor]:
    """Expected cost [M] of each (policy, dynamics, cost) triple, on the CPU (the step-size
    bookkeeping lives there on every device).

    backend "warp" (the default where Warp runs float64 on the device): each triple is one launch
    of the Warp forward-pass kernel (`warp_expected_cost`). "torch": the triples' conditions are cut
    into pieces and packed into blocks of at most `block` conditions, one torch forward
    pass per block (its Python loop over t paid once per block; the state marginals alone are
    ~3 MB per condition, the joint [x; u] covariance is never formed).
    """
    dev = triples[0][0].K.device
    if _expected_cost_name(backend, triples[0][0].K) == "warp":
        return [warp_expected_cost(pol.K, pol.k, pol.cov, dyn, cost).cpu() for pol, dyn, cost in triples]
    pieces = [(i, m0, min(m0 + block, pol.M)) for i, (pol, _, _) in enumerate(triples)
              for m0 in range(0, pol.M, block)]
    blocks, cur, size = [], [], 0
    for pc in pieces:
        if cur and size + pc[2] - pc[1] > block:
            blocks.append(cur)
            cur, size = [], 0
        cur.append(pc)
        size += pc[2] - pc[1]
    blocks.append(cur)
    out = []
    for blk in blocks:
        def cat(j, names):
            return [torch.cat([getattr(triples[i][j], n)[m0:m1].to(dev) for i, m0, m1 in blk])
                    for n in names]
        K, k, C = cat(0, ("K", "k", "cov"))
        dyn = LinearGaussianDynamics(*cat(1, ("F", "f", "cov", "x0_mean", "x0_cov")), validate=False)
        cost = QuadraticCost(*cat(2, ("L", "l", "c")), validate=False)
        out.append(laplace_expected_cost(K, k, C, dyn, cost).cpu())
    return list(torch.cat(out).split([pol.M for pol, _, _ in triples]))
