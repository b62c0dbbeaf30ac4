"""Fused LQG sweeps on Warp: one kernel launch evaluates P candidate multiplier sets.

Two kernels: a thread per candidate (`_sweep_kernels`, the default; `WarpSweep`) or a thread block
per candidate sharing each time step's products through Warp tiles (`_sweep_tiles`, for the GPU;
`WarpTilesSweep`, `accel.sweep=warp_tiles`), the same numbers to rounding.

`FusedSweep` converts an update's fixed data (dynamics, task cost, the reference policies and
their -log q quadratics) to Warp arrays once; `run` then takes the candidates (condition index,
term weights, validity) and returns per candidate the KL to each reference, the expected cost,
a success flag, and the gains in the layout of `backward_pass_batched`. Zero-copy on CUDA and
CPU (Warp arrays alias the torch tensors). See `_sweep_kernels` for the kernel.

The accelerated implementations of the LQG pieces, beside their torch references:
`WarpSweep` (a `dgps.lqg.sweep.SweepBackend`; reference `dgps.lqg.sweep.TorchSweep`) and
`warp_expected_cost` (an `ExpectedCost` of `dgps.lqg.backends`; reference
`dgps.lqg.forward.laplace_expected_cost`), one thread per policy in `_cost_kernels`.
"""
from __future__ import annotations

import contextlib
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import torch

from dgps.lqg.backward import BatchedPolicy, augmented_dynamics, finish_policy
from dgps.lqg.sweep import multiplier_roles
from dgps.lqg.types import LinearGaussianDynamics, LinearGaussianPolicy, QuadraticCost

KERNELS = ("thread", "tiles")

__all__ = ["FusedSweep", "KERNELS", "WarpSweep", "WarpTilesSweep", "warp_expected_cost", "available", "cpu_threads", "set_cpu_threads"]

# CPU launches of Warp kernels run on one core; the candidates of a sweep are independent, so
# they are split over this many Python threads (ctypes releases the GIL while a kernel runs).
# Results do not depend on it (each candidate's arithmetic is the same in any split).
_CPU_THREADS = [max(1, min(8, int(os.environ.get("DGPS_LQG_THREADS", os.cpu_count() or 1))))]
_POOL: dict[int, ThreadPoolExecutor] = {}
_CPU_TILE_LOCK = threading.Lock()


def cpu_threads() -> int:
    """Threads that share a fused sweep on the CPU (env DGPS_LQG_THREADS, default: the cores, at
    most 8)."""
    return _CPU_THREADS[0]


def set_cpu_threads(n: int) -> None:
    if int(n) < 1:
        raise ValueError(f"n: threads must be >= 1, got {n}")
    _CPU_THREADS[0] = int(n)


def available(device: torch.device, dtype: torch.dtype) -> bool:
    """True where the fused sweep can run: float64 on the CPU or CUDA, with warp-lang installed."""
    if dtype != torch.float64 or device.type not in ("cpu", "cuda"):
        return False
    try:
        import warp  # noqa: F401
    except ImportError:  # pragma: no cover - warp-lang is a dependency
        return False
    return True


class FusedSweep:
    """Fixed data of one update on the device, as Warp arrays (see the module docstring).

    dyn [M]; cost [M]; refs: reference policies [M] each (prior first); stacked
    [M, T, 1 + len(refs), (dZ+1)^2] from `stack_terms(cost, [-log q for q in refs])`, or None:
    the same terms built on the device by one kernel launch (to rounding; at the paper's size
    the torch ops on [M, T] batches of small matrices took 45 ms, the launch 7 ms on 2 CPU
    threads).
    """

    def __init__(self, dyn: LinearGaussianDynamics, cost: QuadraticCost,
                 refs: list[LinearGaussianPolicy], stacked: torch.Tensor | None = None,
                 kernel: str = "thread", block_dim: int = 64):
        import warp as wp  # local, as the kernel modules: `import dgps.lqg` stays free of Warp

        import dgps.lqg._sweep_kernels as _sweep_kernels

        if kernel not in KERNELS:
            raise ValueError(f"kernel: expected one of {KERNELS}, got {kernel!r}")
        if int(block_dim) < 1:
            raise ValueError(f"block_dim: threads per candidate must be >= 1, got {block_dim}")
        wp.init()
        self.kernel, self.block_dim = kernel, int(block_dim)
        self.M, self.T, self.dX, self.dU = dyn.M, dyn.T, dyn.dX, dyn.dU
        self.n_refs = len(refs)
        self.k = _sweep_kernels.build(self.dX, self.dU, self.n_refs)
        self.device = dyn.F.device
        self._wp_device = wp.device_from_torch(self.device)
        dX, dU, M, T = self.dX, self.dU, self.M, self.T
        n = dX + dU + 1
        c = lambda t: t.detach().to(torch.float64).contiguous()  # noqa: E731
        Fb = c(augmented_dynamics(dyn))  # a new tensor (torch.cat): zeroed in place
        Fb[:, -1] = 0.0  # step T-1 has no successor; the kernel's backward pass reads it as zeros
        f64 = torch.float64
        St = (torch.empty(M, T, 1 + self.n_refs, n, n, dtype=f64, device=self.device)
              if stacked is None else c(stacked.reshape(M, T, 1 + self.n_refs, n, n)))
        # keep the torch tensors alive: the Warp arrays alias their memory
        self._keep = {
            "Fb": Fb,
            "St": St,
            "F": c(dyn.F), "f": c(dyn.f), "W": c(dyn.cov), "x0": c(dyn.x0_mean),
            "S0": c(dyn.x0_cov), "L": c(cost.L), "l": c(cost.l), "c": c(cost.c),
            "Kq": c(torch.stack([q.K for q in refs], 1)),
            "kq": c(torch.stack([q.k for q in refs], 1)),
            "Pq": c(torch.stack([q.inv_cov for q in refs], 1)),
            "ldq": c(torch.stack([q.logdet for q in refs], 1)),
        }
        k, s = self.k, self._keep
        ft = lambda name, dtype=None: wp.from_torch(s[name], dtype=dtype)  # noqa: E731
        self._args = [ft("Fb", k.mat_an), ft("St", k.mat_nn), ft("F", k.mat_xz), ft("f", k.vec_x),
                      ft("W", k.mat_xx), ft("x0", k.vec_x), ft("S0", k.mat_xx), ft("L", k.mat_zz),
                      ft("l", k.vec_z), ft("c"), ft("Kq", k.mat_ux), ft("kq", k.vec_u),
                      ft("Pq", k.mat_uu), ft("ldq")]
        if stacked is None:  # one launch over (m, t); on the CPU split over m like a sweep
            args = [ft("L", k.mat_zz), ft("l", k.vec_z), ft("Kq", k.mat_ux), ft("kq", k.vec_u),
                    ft("Pq", k.mat_uu), wp.from_torch(St.reshape(M, T, -1, n * n))]
            dev = self._wp_device
            if self.device.type == "cuda":
                with wp.ScopedStream(wp.stream_from_torch(self.device)):
                    wp.launch(k.stack, dim=(M, T), inputs=args, device=dev)
            else:
                _on_cpu_threads(M, lambda lo, hi: wp.launch(
                    k.stack, dim=(hi - lo, T), inputs=[x[lo:hi] for x in args], device=dev))
        if kernel == "tiles":
            self._init_tiles(dyn)

    def _init_tiles(self, dyn: LinearGaussianDynamics) -> None:
        """The block kernel's inputs (`_sweep_tiles`): the same tensors as row-stacked 2-d
        arrays, plus the zero-padded noise W_bar, the initial second moment E[x_bar x_bar'] and
        the references' [K_q, k_q]."""
        import warp as wp

        import dgps.lqg._sweep_tiles as _sweep_tiles

        s, dX, M, T = self._keep, self.dX, self.M, self.T
        a, n = dX + 1, dX + self.dU + 1
        self.kt = _sweep_tiles.build(dX, self.dU, self.n_refs, self.block_dim)
        Wb = torch.zeros(M, T, a, a, dtype=torch.float64, device=self.device)
        Wb[..., :dX, :dX] = s["W"]
        mu, S0 = s["x0"], s["S0"]
        M20 = torch.zeros(M, a, a, dtype=torch.float64, device=self.device)
        M20[:, :dX, :dX] = S0 + mu[:, :, None] * mu[:, None, :]
        M20[:, :dX, dX] = mu
        M20[:, dX, :dX] = mu
        M20[:, dX, dX] = 1.0
        s["Wb"], s["M20"] = Wb, M20
        s["Kqb"] = torch.cat([s["Kq"], s["kq"].unsqueeze(-1)], -1).contiguous()
        rows = lambda name, c: wp.from_torch(s[name].reshape(-1, c))  # noqa: E731
        self._args_tiles = [rows("Fb", n), rows("St", n), rows("Wb", a), rows("M20", a),
                            wp.from_torch(s["c"]), rows("Kqb", a), rows("Pq", self.dU),
                            wp.from_torch(s["ldq"])]

    def run(self, cand_m: torch.Tensor, weights: torch.Tensor, valid: torch.Tensor,
            want_policy: bool = False):
        """Evaluate P candidates.

        cand_m long [P] (condition of each candidate, in [0, M)); weights [P, 1 + n_refs]
        (per quadratic term, already divided by D); valid bool [P].
        Returns (kl [P, n_refs], cost [P], ok bool [P], policy): policy is a BatchedPolicy with
        C = P candidates of M = 1 (cand_m says whose) when want_policy, else None. Failed
        candidates (Q_uu not positive definite, D <= 0, non-finite results) have ok False and
        zero statistics.
        """
        import warp as wp

        P, T, dU, a = cand_m.shape[0], self.T, self.dU, self.dX + 1
        dev = self.device
        f64 = torch.float64
        G = torch.empty(P, T, dU, a, dtype=f64, device=dev)
        Rc = torch.empty(P, T, dU, dU, dtype=f64, device=dev)
        kl = torch.empty(P, self.n_refs, dtype=f64, device=dev)
        cost = torch.empty(P, dtype=f64, device=dev)
        ok = torch.empty(P, dtype=torch.int32, device=dev)
        k = self.k
        inputs = [wp.from_torch(cand_m.to(torch.int32).contiguous()),
                  wp.from_torch(weights.to(f64).contiguous()),
                  wp.from_torch(valid.to(torch.int32).contiguous()), *self._args, T]
        if self.kernel == "tiles":
            inputs[3:-1] = self._args_tiles
            outputs = [wp.from_torch(G.view(-1, a)), wp.from_torch(Rc.view(-1, dU))]
            launch = lambda args, dim: wp.launch_tiled(  # noqa: E731
                self.kt.sweep, dim=[dim], inputs=args, block_dim=self.block_dim, device=self._wp_device)
        else:
            outputs = [wp.from_torch(G, dtype=k.mat_ua), wp.from_torch(Rc, dtype=k.mat_uu)]
            launch = lambda args, dim: wp.launch(  # noqa: E731
                k.sweep, dim=dim, inputs=args, device=self._wp_device)
        outputs += [wp.from_torch(kl), wp.from_torch(cost), wp.from_torch(ok)]
        if dev.type == "cuda":
            with wp.ScopedStream(wp.stream_from_torch(dev)):
                launch(inputs + outputs, P)
        elif self.kernel == "tiles":
            # one launch, under a lock: Warp's CPU tile kernels share one process-wide
            # shared-memory arena (warp/native/tile.h, not thread-local), so two at once corrupt
            # each other's tiles
            with _CPU_TILE_LOCK:
                launch(inputs + outputs, P)
        else:
            self._launch_cpu(launch, inputs, outputs, P)
        okb = ok.bool()
        kl = torch.where(okb[:, None], kl, 0.0)
        cost = torch.where(okb, cost, 0.0)
        policy = None
        if want_policy:
            policy = finish_policy(G.unsqueeze(0), Rc.unsqueeze(0), okb.unsqueeze(0), self.dX)
        return kl, cost, okb, policy

    @staticmethod
    def _launch_cpu(launch, inputs, outputs, P: int) -> None:
        """launch(args, dim) of the thread kernel over P candidates, split in contiguous chunks
        over `cpu_threads()` threads."""
        def part(lo, hi):
            args = [x[lo:hi] for x in inputs[:3]] + inputs[3:] + [x[lo:hi] for x in outputs]
            launch(args, hi - lo)

        _on_cpu_threads(P, part)


def _on_cpu_threads(P: int, part) -> None:
    """part(lo, hi) over [0, P) in `cpu_threads()` contiguous chunks, one Python thread each (a
    Warp CPU launch runs on one core and releases the GIL)."""
    n = min(cpu_threads(), P)
    if n <= 1:
        part(0, P)
        return
    bounds = [P * i // n for i in range(n + 1)]
    pool = _POOL.get(n)
    if pool is None:
        pool = _POOL[n] = ThreadPoolExecutor(n, thread_name_prefix="dgps-lqg")
    for f in [pool.submit(part, bounds[i], bounds[i + 1]) for i in range(n)]:
        f.result()


class WarpSweep:
    """The dual solver's sweep (`dgps.lqg.sweep.SweepBackend`) on the fused kernel: the root
    problem's data as Warp arrays once (`FusedSweep`), shared by the subsets made by
    `prob.select` (candidates carry their root condition index, `prob._root_idx`)."""

    name = "warp"
    kernel = "thread"

    def __init__(self, prob):
        # the augmented cost's references as in TorchSweep: pbar, then the g and b it weighs
        refs = [prob.prior] + [q for q in (prob.pull, prob.push) if q is not None]
        self.fused = FusedSweep(prob.dyn, prob.cost, refs, kernel=self.kernel)

    def for_subset(self, prob) -> "WarpSweep":
        return self  # the kernel reads the root's terms

    def __call__(self, prob, eta, omega, nu, rows: torch.Tensor, want_policy: bool):
        m, C = eta.shape
        # the divisor and the weights of -log g / -log b in the problem's multiplier order
        # (dgps.lqg.sweep.multiplier_roles; paper: D = eta + omega - nu, omega, -nu)
        D, w_g, w_b = multiplier_roles(eta, omega, nu, prob.multiplier_order)
        valid = D > 0
        Ds = torch.where(valid, D, torch.ones_like(D))
        zero = torch.zeros_like(eta)
        jg, jb = prob._ref_cols["good"], prob._ref_cols["bad"]  # reference index in the root
        use_g = jg is not None and prob.good is not None  # the constraints' KLs
        use_b = jb is not None and prob.bad is not None
        cols = [torch.ones_like(eta), eta] + [zero] * (self.fused.n_refs - 1)
        if jg is not None and prob.pull is not None:
            cols[1 + jg] = w_g
        if jb is not None and prob.push is not None:
            cols[1 + jb] = w_b
        w = torch.stack(cols, -1) / Ds.unsqueeze(-1)
        cand_m = prob._root_idx[rows][:, None].expand(m, C).reshape(-1)
        kl, cost, ok, bp = self.fused.run(cand_m, w.reshape(m * C, -1), valid.reshape(-1), want_policy)
        kl = kl.reshape(m, C, -1)
        out = {"kl_prior": kl[..., 0], "kl_good": kl[..., jg] if use_g else zero,
               "kl_bad": kl[..., jb] if use_b else zero, "cost": cost.reshape(m, C),
               "ok": ok.reshape(m, C)}
        if bp is not None:
            bp = BatchedPolicy(*(t.reshape(m, C, *t.shape[2:]) for t in
                                 (bp.K, bp.k, bp.cov, bp.prec_chol, bp.logdet)),
                               bp.ok.reshape(m, C))
        return out, bp


class WarpTilesSweep(WarpSweep):
    """`WarpSweep` on the block kernel (`_sweep_tiles`): a thread block per candidate shares each
    time step's products (for the GPU; on the CPU a block is one thread and the thread kernel is
    faster). The same numbers as WarpSweep to rounding."""

    name = "warp_tiles"
    kernel = "tiles"


def warp_expected_cost(K: torch.Tensor, k: torch.Tensor, cov: torch.Tensor, dyn: LinearGaussianDynamics,
                       cost: QuadraticCost) -> torch.Tensor:
    """Laplace expected cost [M] of the policies (K [M, T, dU, dX], k, cov) under `dyn`: one
    thread per policy in a Warp kernel, the loop over t inside it (float64 on the CPU or CUDA).
    The same numbers as `dgps.lqg.forward.laplace_expected_cost` to rounding
    (tests/test_lqg_forward.py); non-finite inputs give non-finite costs."""
    import warp as wp

    import dgps.lqg._cost_kernels as _cost_kernels

    if K.dtype != torch.float64:
        raise ValueError(f"backend: 'warp' needs float64, got {K.dtype}")
    wp.init()
    kern = _cost_kernels.build(dyn.dX, dyn.dU)
    c = lambda t: t.detach().to(K.device, torch.float64).contiguous()  # noqa: E731
    keep = [c(K), c(k), c(cov), c(dyn.F), c(dyn.f), c(dyn.cov), c(dyn.x0_mean), c(dyn.x0_cov),
            c(cost.L), c(cost.l), c(cost.c)]
    types = [kern.mat_ux, kern.vec_u, kern.mat_uu, kern.mat_xz, kern.vec_x, kern.mat_xx, kern.vec_x,
             kern.mat_xx, kern.mat_zz, kern.vec_z, None]
    out = torch.empty(dyn.M, dtype=torch.float64, device=K.device)
    args = [wp.from_torch(t, dtype=d) for t, d in zip(keep, types)] + [dyn.T, wp.from_torch(out)]
    on_cuda = K.device.type == "cuda"  # on torch's current stream there
    with wp.ScopedStream(wp.stream_from_torch(K.device)) if on_cuda else contextlib.nullcontext():
        wp.launch(kern.expected_cost, dim=dyn.M, inputs=args, device=wp.device_from_torch(K.device))
    return out
