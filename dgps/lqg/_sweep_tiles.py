"""Warp kernel of one fused LQG sweep with one thread block per candidate: the products inside a
time step are shared by the block's threads through Warp's tile primitives (shared memory).

`_sweep_kernels.sweep` runs a candidate's whole recursion in one thread. On a GPU that thread's
~12k dependent multiply-adds per step are the sweep's latency, however many candidates run beside
it (at the paper's size a sweep of 4 conditions leaves the GPU all but idle). Here a block of
`block_dim` threads runs each step's products cooperatively, so the critical path of a step is a
few dozen dot products of length n = dZ + 1 instead of the whole step.

The math is the thread kernel's (backward pass, forward pass, KL to each reference, Laplace
expected cost), written in augmented form so that each piece is a tile product:
- backward: Q = sum_j w_j St_j + Fb' V Fb; L L' = Q_uu; [K, k] = -Q_uu^{-1} Q_ua (stored as
  G = Q_uu^{-1} Q_ua, the thread kernel's layout); V = sym(Q_aa - Q_ua' G).
- forward: the state is carried as its second moment M2 = E[x_bar x_bar'] [a, a] (x_bar = [x; 1],
  so M2[dX, dX] = 1 and M2[:dX, dX] is the mean). With K_bar = [K, k] = -G acting on x_bar,
  Z = E[z_bar z_bar'] = [[M2, M2 K_bar'], [K_bar M2, K_bar M2 K_bar' + Sigma]] (z_bar = [x; 1; u]);
  the step's expected cost is 0.5 tr(St_0 Z) + c (St_0 is the task cost's augmented matrix), the
  KL to reference (K_q, k_q, P_q) is 0.5 (tr(P_q (D M2 D' + Sigma)) - dU + log det Sigma_q -
  log det Sigma) with D = K_bar - [K_q, k_q], and M2' = sym(Fb Z Fb') + W_bar.
  Every quantity is linear in the second moments, so the mean and covariance of the thread kernel
  never need to be formed; the numbers agree with it to rounding (tests/test_lqg_tiles.py).

Inputs are the `FusedSweep` tensors viewed as row-stacked 2-d float64 arrays (tile loads want
2-d arrays; Warp arrays have at most 4 dimensions): matrix (i0, i1, ...) of a [..., r, c] tensor
is rows (flat index) * r .. + r. Generated per (dX, dU, number of references, block size);
float64 only. MathDx (cuBLASDx / cuSolverDx) is off: at these sizes the cooperative fallbacks
are what a step needs, and they compile in seconds instead of minutes of LTO.

Tiles handed to tile_cholesky and tile_cholesky_solve are contiguous copies, not views of Q:
in warp-lang 1.19 the factor of a strided view solves wrongly (the factor inherits the view's
strides; checked on the CPU fallback). A shared tile is never overwritten from a register tile
computed from that same tile: `tile_assign` from a register tile writes without waiting for the
block's reads (warp/native/tile.h), which only a GPU would show.

Do not add `from __future__ import annotations` here: Warp reads the annotation objects.
"""
import functools
from types import SimpleNamespace

import warp as wp


@functools.lru_cache(maxsize=None)
def build(dX: int, dU: int, n_refs: int, block_dim: int) -> SimpleNamespace:
    scalar = wp.float64
    dZ = dX + dU
    a, n = dX + 1, dZ + 1
    R = n_refs
    NT = 1 + n_refs
    mod = wp.get_module(f"dgps_lqg_sweep_tiles_x{dX}_u{dU}_r{n_refs}_b{block_dim}")
    wp.set_module_options({"enable_backward": False, "block_dim": block_dim,
                           "enable_mathdx_gemm": False, "enable_mathdx_solver": False}, module=mod)
    vec_r = wp.types.vector(length=R, dtype=scalar)
    half, zero, one = scalar(0.5), scalar(0.0), scalar(1.0)

    @wp.kernel(module=mod)
    def sweep(
        cand_m: wp.array(dtype=wp.int32),  # [P] condition of each candidate
        weights: wp.array2d(dtype=scalar),  # [P, NT] (already divided by D)
        valid: wp.array(dtype=wp.int32),  # [P]
        Fb: wp.array2d(dtype=scalar),  # [M*T*a, n] augmented dynamics (Fb[m, T-1] = 0)
        St: wp.array2d(dtype=scalar),  # [M*T*NT*n, n] augmented quadratic terms
        Wb: wp.array2d(dtype=scalar),  # [M*T*a, a] dynamics noise, zero-padded to x_bar
        M20: wp.array2d(dtype=scalar),  # [M*a, a] E[x_bar x_bar'] at t = 0
        cc: wp.array2d(dtype=scalar),  # [M, T] the task cost's constant
        Kqb: wp.array2d(dtype=scalar),  # [M*R*T*dU, a] references [K_q, k_q]
        Pq: wp.array2d(dtype=scalar),  # [M*R*T*dU, dU] their precisions
        ldq: wp.array3d(dtype=scalar),  # [M, R, T] log det of their covariances
        T: int,
        G_out: wp.array2d(dtype=scalar),  # [P*T*dU, a] Q_uu^{-1} [Q_ux, Q_u] = -[K, k]
        R_out: wp.array2d(dtype=scalar),  # [P*T*dU, dU] lower Cholesky factor of Q_uu
        kl_out: wp.array2d(dtype=scalar),  # [P, R]
        cost_out: wp.array(dtype=scalar),  # [P]
        ok_out: wp.array(dtype=wp.int32),  # [P]
    ):
        # every thread of the block runs the scalar code with the same values (scalars come
        # from tile_extract), so the branches below are uniform over the block
        p, lane = wp.tid()
        m = cand_m[p]
        for r in range(R):
            kl_out[p, r] = zero
        cost_out[p] = zero
        ok_out[p] = 0
        if valid[p] == 0:
            return
        V = wp.tile_zeros(shape=(a, a), dtype=scalar, storage="shared")
        Vf = wp.tile_zeros(shape=(a, a), dtype=scalar, storage="shared")  # V before symmetrizing
        Q = wp.tile_zeros(shape=(n, n), dtype=scalar, storage="shared")
        Quu = wp.tile_zeros(shape=(dU, dU), dtype=scalar, storage="shared")
        Qua = wp.tile_zeros(shape=(dU, a), dtype=scalar, storage="shared")
        # backward pass, V_T = 0
        for tt in range(T):
            t = T - 1 - tt
            base = (m * T + t) * NT
            wp.tile_assign(Q, wp.tile_load(St, shape=(n, n), offset=(base * n, 0)) * weights[p, 0])
            for j in range(1, NT):
                wj = weights[p, j]
                if wj != zero:  # omega or nu = 0: skip the term's load (adds exact zeros)
                    wp.tile_axpy(wj, wp.tile_load(St, shape=(n, n), offset=((base + j) * n, 0)), Q)
            Fbt = wp.tile_load(Fb, shape=(a, n), offset=((m * T + t) * a, 0), storage="shared")
            VF = wp.tile_matmul(V, Fbt)
            wp.tile_matmul(wp.tile_transpose(Fbt), VF, Q)  # Q += Fb' V Fb
            wp.tile_assign(Quu, wp.tile_view(Q, offset=(a, a), shape=(dU, dU)))
            wp.tile_assign(Qua, wp.tile_view(Q, offset=(a, 0), shape=(dU, a)))
            Lch = wp.tile_cholesky(Quu)
            okf = int(1)
            for i in range(dU):
                if not (wp.tile_extract(Lch, i, i) > zero):  # not positive definite (or NaN)
                    okf = 0
            if okf == 0:
                return
            sol = wp.tile_cholesky_solve(Lch, Qua)
            wp.tile_assign(Vf, wp.tile_view(Q, offset=(0, 0), shape=(a, a)))
            wp.tile_matmul(wp.tile_transpose(Qua), sol, Vf, alpha=scalar(-1.0))
            # into another tile: a register tile's assignment does not wait for the other
            # threads' reads, and each thread reads the transposed element of another's
            wp.tile_assign(V, wp.tile_map(wp.add, Vf, wp.tile_transpose(Vf)) * half)
            wp.tile_store(G_out, sol, offset=((p * T + t) * dU, 0))
            wp.tile_store(R_out, Lch, offset=((p * T + t) * dU, 0))
        # forward pass with KLs and the Laplace expected cost
        eye = wp.tile_diag_add(wp.tile_zeros(shape=(dU, dU), dtype=scalar, storage="shared"),
                               wp.tile_ones(shape=dU, dtype=scalar, storage="shared"))
        M2 = wp.tile_zeros(shape=(a, a), dtype=scalar, storage="shared")
        wp.tile_assign(M2, wp.tile_load(M20, shape=(a, a), offset=(m * a, 0)))
        Z = wp.tile_zeros(shape=(n, n), dtype=scalar, storage="shared")
        cost = zero
        kl = vec_r()
        for t in range(T):
            sol = wp.tile_load(G_out, shape=(dU, a), offset=((p * T + t) * dU, 0), storage="shared")
            Lf = wp.tile_load(R_out, shape=(dU, dU), offset=((p * T + t) * dU, 0), storage="shared")
            logdet = zero  # log det Sigma = -2 sum log L_ii (Sigma = Q_uu^{-1})
            for i in range(dU):
                logdet -= scalar(2.0) * wp.log(wp.tile_extract(Lf, i, i))
            cov = wp.tile_cholesky_solve(Lf, eye)
            # Z = E[z_bar z_bar'] with K_bar = -sol
            MK = wp.tile_matmul(M2, wp.tile_transpose(sol), alpha=scalar(-1.0))  # M2 K_bar' [a, dU]
            KMK = wp.tile_matmul(sol, MK, alpha=scalar(-1.0))  # K_bar M2 K_bar' [dU, dU]
            wp.tile_assign(Z, M2, offset=(0, 0))
            wp.tile_assign(Z, MK, offset=(0, a))
            wp.tile_assign(Z, wp.tile_transpose(MK), offset=(a, 0))
            wp.tile_assign(Z, wp.tile_map(wp.add, KMK, cov), offset=(a, a))
            St0 = wp.tile_load(St, shape=(n, n), offset=(((m * T + t) * NT) * n, 0))
            cost += half * wp.tile_extract(wp.tile_sum(wp.tile_map(wp.mul, St0, Z)), 0) + cc[m, t]
            for r in range(R):
                row = ((m * R + r) * T + t) * dU
                D = wp.tile_map(wp.add, sol, wp.tile_load(Kqb, shape=(dU, a), offset=(row, 0)))  # -(K_bar - Kq_bar)
                DM = wp.tile_matmul(D, M2)
                E = wp.tile_matmul(DM, wp.tile_transpose(D))
                Pr = wp.tile_load(Pq, shape=(dU, dU), offset=(row, 0))
                trPE = wp.tile_extract(wp.tile_sum(wp.tile_map(wp.mul, Pr, wp.tile_map(wp.add, E, cov))), 0)
                kl[r] = kl[r] + half * (trPE - scalar(float(dU)) + ldq[m, r, t] - logdet)
            # M2' = sym(Fb Z Fb') + W_bar (also at t = T - 1, where Fb = 0: the result is unused)
            Fbt = wp.tile_load(Fb, shape=(a, n), offset=((m * T + t) * a, 0), storage="shared")
            ZF = wp.tile_matmul(Z, wp.tile_transpose(Fbt))
            Mn = wp.tile_matmul(Fbt, ZF)
            Ms = wp.tile_map(wp.add, Mn, wp.tile_transpose(Mn)) * half
            wp.tile_assign(M2, wp.tile_map(wp.add, Ms, wp.tile_load(Wb, shape=(a, a), offset=((m * T + t) * a, 0))))
        fin = int(1)
        if not wp.isfinite(cost):
            fin = 0
        for r in range(R):
            kl_out[p, r] = kl[r]
            if not wp.isfinite(kl[r]):
                fin = 0
        cost_out[p] = cost
        ok_out[p] = fin

    return SimpleNamespace(sweep=sweep, module=mod, block_dim=block_dim)
