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


@functools.lru_cache(maxsize=None)
def build(dX: int, dU: int) -> SimpleNamespace:
    scalar = wp.float64
    dZ = dX + dU
    mod = wp.get_module(f"dgps_lqg_cost_x{dX}_u{dU}")
    wp.set_module_options({"enable_backward": False, "max_unroll": 1}, module=mod)
    mat_ux = wp.types.matrix(shape=(dU, dX), dtype=scalar)
    mat_uu = wp.types.matrix(shape=(dU, dU), dtype=scalar)
    mat_xx = wp.types.matrix(shape=(dX, dX), dtype=scalar)
    mat_xu = wp.types.matrix(shape=(dX, dU), dtype=scalar)
    mat_xz = wp.types.matrix(shape=(dX, dZ), dtype=scalar)
    mat_zz = wp.types.matrix(shape=(dZ, dZ), dtype=scalar)
    vec_x = wp.types.vector(length=dX, dtype=scalar)
    vec_u = wp.types.vector(length=dU, dtype=scalar)
    vec_z = wp.types.vector(length=dZ, dtype=scalar)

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
            Kt = K[m, t]
            mu_u = wp.mul(Kt, mu) + kv[m, t]
            KS = wp.mul(Kt, S)
            Suu = wp.mul(KS, wp.transpose(Kt)) + C[m, t]
            # 0.5 z'Lz + l'z + c + 0.5 tr(L Sigma_z), Sigma_z = [[S, SK'], [KS, Suu]]
            Lt = L[m, t]
            z = vec_z()
            for i in range(dX):
                z[i] = mu[i]
            for i in range(dU):
                z[dX + i] = mu_u[i]
            tr = scalar(0.0)
            for i in range(dX):
                for j in range(dX):
                    tr += Lt[i, j] * S[i, j]
            for i in range(dU):
                for j in range(dX):
                    tr += scalar(2.0) * Lt[dX + i, j] * KS[i, j]
                for j in range(dU):
                    tr += Lt[dX + i, dX + j] * Suu[i, j]
            total += scalar(0.5) * wp.dot(z, wp.mul(Lt, z)) + wp.dot(l[m, t], z) + c[m, t] + scalar(0.5) * tr
            if t < T - 1:
                Fxz = F[m, t]
                A = mat_xx()
                Fu = mat_xu()
                for i in range(dX):
                    for j in range(dX):
                        A[i, j] = Fxz[i, j]
                    for j in range(dU):
                        Fu[i, j] = Fxz[i, dX + j]
                A = A + wp.mul(Fu, Kt)
                mu = wp.mul(A, mu) + wp.mul(Fu, kv[m, t]) + f[m, t]
                S = wp.mul(wp.mul(A, S), wp.transpose(A)) + wp.mul(wp.mul(Fu, C[m, t]), wp.transpose(Fu)) + W[m, t]
        cost_out[m] = total

    return SimpleNamespace(expected_cost=expected_cost, mat_ux=mat_ux, mat_uu=mat_uu, mat_xx=mat_xx,
                           mat_xz=mat_xz, mat_zz=mat_zz, vec_x=vec_x, vec_u=vec_u, vec_z=vec_z)
