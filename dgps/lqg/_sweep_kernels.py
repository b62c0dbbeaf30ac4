"""Warp kernel of one fused LQG sweep: backward pass, forward pass, KLs and expected cost of each
candidate multiplier set in one thread, the loops over t inside the kernel.

The torch sweep (backward.py, forward.py, kl.py) runs a Python loop over t with a dozen small
batched ops per step; at the paper's size (T = 500, dX = 12, dU = 3) that per-step overhead, not
arithmetic, bounds a sweep of a few dozen candidates. Here one thread does the whole recursion of
its candidate in registers / local memory, so a sweep costs its arithmetic only (about 12k
multiply-adds per step). The math is exactly that of the torch path (see those modules' docstrings);
the tests check both against each other to 1e-9. The largest products run as in-place native
functions (`_native`, bitwise the Warp-language forms). A second kernel, `stack`, builds the
stacked quadratic terms (the task cost and -log q of each reference) that the sweep reads.

Generated per (dX, dU, number of reference policies); float64 only (the solver's dtype).
Do not add `from __future__ import annotations` here: Warp reads the annotation objects.
"""
import functools
from types import SimpleNamespace

import warp as wp

import dgps.lqg._cost_kernels as _cost_kernels
import dgps.lqg._native as _native


@functools.lru_cache(maxsize=None)
def build(dX: int, dU: int, n_refs: int) -> SimpleNamespace:
    scalar = wp.float64
    dZ = dX + dU
    a, n = dX + 1, dZ + 1  # augmented state [x; 1] and state-action [x; 1; u]
    R = n_refs
    NT = 1 + n_refs  # quadratic terms: the cost, then -log q for each reference policy
    mod = wp.get_module(f"dgps_lqg_sweep_x{dX}_u{dU}_r{n_refs}")
    # loops run as C loops (no unrolling): the bodies are small matrix ops and the compiler
    # vectorizes them; unrolling 16 x 16 x 13 loops only inflates compile time. -O3 (Warp's CPU
    # default is -O2) is 1.18x on a sweep, bitwise the same (no fast-math: FP order is kept).
    wp.set_module_options({"enable_backward": False, "max_unroll": 1, "optimization_level": 3},
                          module=mod)

    mat_an = wp.types.matrix(shape=(a, n), dtype=scalar)
    mat_nn = wp.types.matrix(shape=(n, n), dtype=scalar)
    mat_aa = wp.types.matrix(shape=(a, a), dtype=scalar)
    mat_ua = wp.types.matrix(shape=(dU, a), dtype=scalar)
    # the forward pass's types and per-step functions, shared with the expected-cost kernel
    fw = _cost_kernels.step_funcs(dX, dU)
    mat_uu, mat_ux, mat_xx, mat_xz, mat_zz = fw.mat_uu, fw.mat_ux, fw.mat_xx, fw.mat_xz, fw.mat_zz
    vec_x, vec_u, vec_z = fw.vec_x, fw.vec_u, fw.vec_z
    step_cost, propagate = fw.step_cost, fw.propagate
    # in-place products (no per-op matrix copies; bitwise the Warp-language forms): see _native
    axpy, add_ftvf = _native.axpy(mat_nn), _native.add_ftvf(mat_nn, mat_aa, mat_an)

    @wp.func
    def cholesky(A: mat_uu):
        """Lower factor of A and 1 when A is positive definite, else (anything, 0)."""
        L = mat_uu()
        okf = int(1)
        for j in range(dU):
            s = A[j, j]
            for k in range(j):
                s -= L[j, k] * L[j, k]
            if not (s > scalar(0.0)):  # also catches NaN
                okf = 0
                s = scalar(1.0)
            d = wp.sqrt(s)
            L[j, j] = d
            for i in range(j + 1, dU):
                v = A[i, j]
                for k in range(j):
                    v -= L[i, k] * L[j, k]
                L[i, j] = v / d
        return L, okf

    @wp.func
    def chol_solve(L: mat_uu, B: mat_ua) -> mat_ua:
        """A^{-1} B for A = L L'."""
        Y = mat_ua()
        for c in range(a):
            for i in range(dU):
                v = B[i, c]
                for k in range(i):
                    v -= L[i, k] * Y[k, c]
                Y[i, c] = v / L[i, i]
            for ii in range(dU):
                i = dU - 1 - ii
                v = Y[i, c]
                for k in range(i + 1, dU):
                    v -= L[k, i] * Y[k, c]
                Y[i, c] = v / L[i, i]
        return Y

    @wp.func
    def chol_inverse(L: mat_uu) -> mat_uu:
        """(L L')^{-1}."""
        Li = mat_uu()  # L^{-1}, lower triangular
        for j in range(dU):
            Li[j, j] = scalar(1.0) / L[j, j]
            for i in range(j + 1, dU):
                v = scalar(0.0)
                for k in range(j, i):
                    v -= L[i, k] * Li[k, j]
                Li[i, j] = v / L[i, i]
        return wp.mul(wp.transpose(Li), Li)

    @wp.kernel(module=mod)
    def sweep(
        cand_m: wp.array(dtype=wp.int32),  # [P] condition of each candidate
        weights: wp.array2d(dtype=scalar),  # [P, NT] (already divided by D)
        valid: wp.array(dtype=wp.int32),  # [P] candidates allowed at all (D > 0)
        Fb: wp.array2d(dtype=mat_an),  # [M, T] augmented dynamics x_bar' = Fb z_bar
        St: wp.array3d(dtype=mat_nn),  # [M, T, NT] augmented quadratic terms
        F: wp.array2d(dtype=mat_xz),  # [M, T]
        f: wp.array2d(dtype=vec_x),
        W: wp.array2d(dtype=mat_xx),
        x0: wp.array(dtype=vec_x),  # [M]
        S0: wp.array(dtype=mat_xx),
        Lc: wp.array2d(dtype=mat_zz),  # [M, T] task cost
        lc: wp.array2d(dtype=vec_z),
        cc: wp.array2d(dtype=scalar),
        Kq: wp.array3d(dtype=mat_ux),  # [M, R, T] reference policies
        kq: wp.array3d(dtype=vec_u),
        Pq: wp.array3d(dtype=mat_uu),  # precisions
        ldq: wp.array3d(dtype=scalar),  # log det covariances
        T: int,
        G_out: wp.array2d(dtype=mat_ua),  # [P, T] Q_uu^{-1} [Q_ux, Q_u] = -[K, k]
        R_out: wp.array2d(dtype=mat_uu),  # [P, T] lower Cholesky factor of Q_uu
        kl_out: wp.array2d(dtype=scalar),  # [P, R]
        cost_out: wp.array(dtype=scalar),  # [P]
        ok_out: wp.array(dtype=wp.int32),  # [P]
    ):
        p = wp.tid()
        m = cand_m[p]
        zero = scalar(0.0)
        for r in range(R):
            kl_out[p, r] = zero
        cost_out[p] = zero
        ok_out[p] = 0
        if valid[p] == 0:
            return
        # backward pass, V_T = 0
        V = mat_aa()
        for tt in range(T):
            t = T - 1 - tt
            Q = mat_nn()
            for j in range(NT):
                wj = weights[p, j]
                # 0 * St_j adds exact zeros: skip its 2 KB load (omega or nu = 0, as in
                # the eta-only search and the authors' regime nu = 0)
                if wj != scalar(0.0):
                    axpy(Q, wj, St[m, t, j])  # Q = Q + wj * St[m, t, j]
            # Q = Q + Fb' V Fb, unconditional (no per-step branch): at t = T - 1, V = 0 and
            # Fb[m, T - 1] = 0 (FusedSweep), so this adds exact zeros
            add_ftvf(Q, V, Fb[m, t])
            Quu = mat_uu()
            Qua = mat_ua()
            for i in range(dU):
                for j in range(dU):
                    Quu[i, j] = Q[a + i, a + j]
                for j in range(a):
                    Qua[i, j] = Q[a + i, j]
            Lch, okf = cholesky(Quu)
            if okf == 0:
                return
            sol = chol_solve(Lch, Qua)
            # V = sym(Q_aa - Q_ua' Q_uu^-1 Q_ua) as whole-matrix ops (vectorized), the products
            # subtracted in k order: the same roundings as an element loop
            Vf = mat_aa()
            for i in range(a):
                for j in range(a):
                    Vf[i, j] = Q[i, j]
            for k in range(dU):
                Vf = Vf - wp.outer(Qua[k], sol[k])
            V = scalar(0.5) * (Vf + wp.transpose(Vf))
            G_out[p, t] = sol
            R_out[p, t] = Lch
        # forward pass with KLs and the Laplace expected cost
        mu = x0[m]
        S = S0[m]
        cost = zero
        for t in range(T):
            solf = G_out[p, t]
            Lf = R_out[p, t]
            K = mat_ux()
            kv = vec_u()
            logdet = zero
            for i in range(dU):
                for j in range(dX):
                    K[i, j] = -solf[i, j]
                kv[i] = -solf[i, dX]
                logdet -= scalar(2.0) * wp.log(Lf[i, i])
            cov = chol_inverse(Lf)
            cost += step_cost(Lc[m, t], lc[m, t], cc[m, t], mu, S, K, kv, cov)
            # KL(p_t || q_t) under p's state marginal, per reference policy
            for r in range(R):
                dK = K - Kq[m, r, t]
                dk = kv - kq[m, r, t]
                P = Pq[m, r, t]
                mv = wp.mul(dK, mu) + dk
                PdK = wp.mul(P, dK)
                dKS = wp.mul(dK, S)
                trf = zero
                for i in range(dU):
                    for j in range(dX):
                        trf += PdK[i, j] * dKS[i, j]
                trc = zero
                for i in range(dU):
                    for j in range(dU):
                        trc += P[i, j] * cov[i, j]
                kl_out[p, r] = kl_out[p, r] + scalar(0.5) * (
                    trc - scalar(float(dU)) + ldq[m, r, t] - logdet + wp.dot(mv, wp.mul(P, mv)) + trf)
            # also at t = T - 1 (the result is unused): no per-step select of mu and S
            mu_n = vec_x()
            Sn = mat_xx()
            propagate(mu_n, Sn, F[m, t], f[m, t], W[m, t], K, kv, cov, mu, S)
            mu = mu_n
            S = scalar(0.5) * (Sn + wp.transpose(Sn))
        cost_out[p] = cost
        fin = int(1)
        if not wp.isfinite(cost):
            fin = 0
        for r in range(R):
            if not wp.isfinite(kl_out[p, r]):
                fin = 0
        ok_out[p] = fin

    @wp.func
    def zb(i: int) -> int:
        """Index in z_bar = [x; 1; u] of entry i of z = [x; u]."""
        return i + wp.where(i < dX, 0, 1)

    @wp.kernel(module=mod)
    def stack(
        Lc: wp.array2d(dtype=mat_zz),  # [M, T] task cost
        lc: wp.array2d(dtype=vec_z),
        Kq: wp.array3d(dtype=mat_ux),  # [M, R, T] reference policies
        kq: wp.array3d(dtype=vec_u),
        Pq: wp.array3d(dtype=mat_uu),  # precisions
        St: wp.array4d(dtype=scalar),  # [M, T, NT, n * n] out: the augmented quadratic terms
    ):
        """stack_terms(cost, [policy_log_density_quadratic(q) for q in refs]) in one launch, each
        0.5 z'Lz + l'z written as the augmented matrix of z_bar element by element (no matrix
        copies): -log q(u|x) has L = sym([[K'PK, -K'P], [-PK, P]]), l = [K'Pk; -Pk]."""
        m, t = wp.tid()
        L = Lc[m, t]
        l = lc[m, t]
        for i in range(dZ):
            for k in range(dZ):
                St[m, t, 0, zb(i) * n + zb(k)] = L[i, k]
            St[m, t, 0, zb(i) * n + dX] = l[i]
            St[m, t, 0, dX * n + zb(i)] = l[i]
        St[m, t, 0, dX * n + dX] = scalar(0.0)
        half = scalar(0.5)
        for r in range(R):
            j = 1 + r
            K = Kq[m, r, t]
            P = Pq[m, r, t]
            PK = wp.mul(P, K)
            KPK = wp.mul(wp.transpose(K), PK)
            Pk = wp.mul(P, kq[m, r, t])
            KPk = wp.mul(wp.transpose(K), Pk)
            for i in range(dX):
                for k in range(dX):
                    St[m, t, j, i * n + k] = half * (KPK[i, k] + KPK[k, i])
                for k in range(dU):
                    St[m, t, j, i * n + dX + 1 + k] = -PK[k, i]
                    St[m, t, j, (dX + 1 + k) * n + i] = -PK[k, i]
                St[m, t, j, i * n + dX] = KPk[i]
                St[m, t, j, dX * n + i] = KPk[i]
            for i in range(dU):
                for k in range(dU):
                    St[m, t, j, (dX + 1 + i) * n + dX + 1 + k] = half * (P[i, k] + P[k, i])
                St[m, t, j, (dX + 1 + i) * n + dX] = -Pk[i]
                St[m, t, j, dX * n + dX + 1 + i] = -Pk[i]
            St[m, t, j, dX * n + dX] = scalar(0.0)

    return SimpleNamespace(sweep=sweep, stack=stack, mat_an=mat_an, mat_nn=mat_nn, mat_ua=mat_ua,
                           mat_uu=mat_uu, mat_ux=mat_ux, mat_xx=mat_xx, mat_xz=mat_xz,
                           mat_zz=mat_zz, vec_x=vec_x, vec_u=vec_u, vec_z=vec_z, module=mod)
