"""Warp kernel of the Laplace expected cost of given TVLG policies under linear-Gaussian dynamics:
one thread per policy runs the forward pass over t and sums the cost (forward.py's math).

The torch path (`state_marginals` + `expected_cost_batched`) is a Python loop over t with a dozen
small ops per step, about 0.2 s at T = 500 whatever the number of policies; the step-size rule
needs three to five of these costs every iteration, on the loop's critical path.

Generated per (dX, dU); float64 only. Do not add `from __future__ import annotations` here: Warp
reads the annotation objects.
"""
import functools
from types import SimpleNamespace

import warp as wp

import dgps.lqg._native as _native


@functools.lru_cache(maxsize=None)
def step_funcs(dX: int, dU: int) -> SimpleNamespace:
    """The matrix types of (dX, dU) and the two per-step Warp functions of a forward pass, shared
    with the fused sweep kernel (`_sweep_kernels`):
    step_cost(L, l, c, mu, S, K, k, C) (by reference): the Laplace expected cost of step t,
        0.5 z'Lz + l'z + c + 0.5 tr(L Sigma_z), z = [mu; K mu + k], Sigma_z = [[S, SK'], [KS, KSK' + C]];
    propagate(mu', S', F, f, W, K, k, C, mu, S), by reference, writes mu' = (Fx + Fu K) mu + Fu k + f
        and S' = A S A' + Fu C Fu' + W with A = Fx + Fu K (not symmetrized).
    """
    scalar = wp.float64
    dZ = dX + dU
    t = SimpleNamespace(scalar=scalar)
    t.mat_ux = wp.types.matrix(shape=(dU, dX), dtype=scalar)
    t.mat_uu = wp.types.matrix(shape=(dU, dU), dtype=scalar)
    t.mat_xx = wp.types.matrix(shape=(dX, dX), dtype=scalar)
    t.mat_xu = wp.types.matrix(shape=(dX, dU), dtype=scalar)
    t.mat_xz = wp.types.matrix(shape=(dX, dZ), dtype=scalar)
    t.mat_zz = wp.types.matrix(shape=(dZ, dZ), dtype=scalar)
    t.vec_x = wp.types.vector(length=dX, dtype=scalar)
    t.vec_u = wp.types.vector(length=dU, dtype=scalar)
    t.vec_z = wp.types.vector(length=dZ, dtype=scalar)
    mat_ux, mat_uu, mat_xx = t.mat_ux, t.mat_uu, t.mat_xx
    mat_xz, mat_zz, vec_x, vec_u, vec_z = t.mat_xz, t.mat_zz, t.vec_x, t.vec_u, t.vec_z

    # both in place, by reference (no copies of the 15 x 15 and 12 x 12 inputs and
    # intermediates): see _native
    step_cost = _native.step_cost(vec_x, vec_u, vec_z, mat_xx, mat_ux, mat_uu, mat_zz)
    propagate = _native.propagate(vec_x, vec_u, mat_xx, mat_xz, mat_ux, mat_uu)

    t.step_cost, t.propagate = step_cost, propagate
    return t


@functools.lru_cache(maxsize=None)
def build(dX: int, dU: int) -> SimpleNamespace:
    f = step_funcs(dX, dU)
    scalar = f.scalar
    mod = wp.get_module(f"dgps_lqg_cost_x{dX}_u{dU}")
    wp.set_module_options({"enable_backward": False, "max_unroll": 1}, module=mod)
    mat_ux, mat_uu, mat_xx, mat_xz, mat_zz = f.mat_ux, f.mat_uu, f.mat_xx, f.mat_xz, f.mat_zz
    vec_x, vec_u, vec_z = f.vec_x, f.vec_u, f.vec_z
    step_cost, propagate = f.step_cost, f.propagate

    @wp.kernel(module=mod)
    def expected_cost(
        K: wp.array2d(dtype=mat_ux),  # [M, T] policy
        kv: wp.array2d(dtype=vec_u),
        C: wp.array2d(dtype=mat_uu),
        F: wp.array2d(dtype=mat_xz),  # [M, T] dynamics
        f: wp.array2d(dtype=vec_x),
        W: wp.array2d(dtype=mat_xx),
        x0: wp.array(dtype=vec_x),  # [M]
        S0: wp.array(dtype=mat_xx),
        L: wp.array2d(dtype=mat_zz),  # [M, T] cost
        l: wp.array2d(dtype=vec_z),
        c: wp.array2d(dtype=scalar),
        T: int,
        cost_out: wp.array(dtype=scalar),  # [M]
    ):
        m = wp.tid()
        mu = x0[m]
        S = S0[m]
        total = scalar(0.0)
        for t in range(T):
            total += step_cost(L[m, t], l[m, t], c[m, t], mu, S, K[m, t], kv[m, t], C[m, t])
            if t < T - 1:
                mu_n = vec_x()
                S_n = mat_xx()
                propagate(mu_n, S_n, F[m, t], f[m, t], W[m, t], K[m, t], kv[m, t], C[m, t], mu, S)
                mu = mu_n
                S = S_n
        cost_out[m] = total

    return SimpleNamespace(expected_cost=expected_cost, module=mod, mat_ux=mat_ux, mat_uu=mat_uu,
                           mat_xx=mat_xx, mat_xz=mat_xz, mat_zz=mat_zz, vec_x=vec_x,
                           vec_u=vec_u, vec_z=vec_z)
