"""Warp kernels for serial chains of revolute joints, generated per (n joints, scalar type).

Everything runs one thread per environment. Loops over bodies are unrolled at code generation
(`range(wp.static(N))`, N <= 16 = Warp's default `max_unroll`), so the recorded kernels are exactly
differentiable by Warp's reverse mode: Warp does not replay loops with run-time bounds in the
adjoint, and every vector/matrix component below is written at most once (Warp's in-place component
writes are only differentiable under that rule; see `wp.config.enable_vector_component_overwrites`).

Dynamics (all quantities in the base frame, which is inertial):
- forward recursion for body i: joint axis z_i, joint origin p_i, COM c_i, world inertia
  Iw_i = R_i I_i R_i^T, angular velocity w_i and, with qdd = 0, angular acceleration wd_i and COM
  acceleration a_i (this is the forward half of recursive Newton-Euler);
- the geometric Jacobians of each COM, Jv_i[:, j] = z_j x (c_i - p_j), Jw_i[:, j] = z_j (j <= i);
- mass matrix M = sum_i m_i Jv_i^T Jv_i + Jw_i^T Iw_i Jw_i (equal to the composite-rigid-body result);
- bias b(q, qd) = c(q, qd) + g(q) = sum_i Jv_i^T m_i (a_i - gravity) + Jw_i^T (Iw_i wd_i +
  w_i x Iw_i w_i), i.e. the Newton-Euler body wrenches projected on the joints (the backward half of
  recursive Newton-Euler written as a Jacobian-transpose sum).

Linearization by forward mode (`linearize_kernel`, its own module so that the kernels above keep
their compiled cache): the state and its tangent [2n, 3n] w.r.t. (q, qd, tau) go through every
substep; `substep_tangent` differentiates the implicit-Euler solve implicitly, with dID/dq and
dID/dqd of the inverse dynamics from `inverse_dynamics_jacobians` (forward-mode Newton-Euler), and
passes or zeroes tangent rows at the clip, the clamp and the velocity stop exactly where Warp's
adjoints do (so it equals the tape's reverse mode to round-off, kinks included).

Do not add `from __future__ import annotations` here: Warp reads the annotation objects.
"""
import functools
from types import SimpleNamespace

import warp as wp


@functools.lru_cache(maxsize=None)
def build(n: int, scalar) -> SimpleNamespace:
    """Generate the types, functions and kernels for an n-joint chain in `scalar` (wp.float32/64)."""
    if not 1 <= n <= 16:
        raise ValueError(f"n joints must be in [1, 16] (loop unrolling limit), got {n}")
    N = n
    # one Warp module per (n, scalar): a single compile for all kernels of this chain size
    mod = wp.get_module(f"physics_chain_n{n}_{scalar.__name__}")
    vec3 = wp.types.vector(length=3, dtype=scalar)
    mat33 = wp.types.matrix(shape=(3, 3), dtype=scalar)
    vecn = wp.types.vector(length=n, dtype=scalar)
    matn = wp.types.matrix(shape=(n, n), dtype=scalar)
    matn3 = wp.types.matrix(shape=(n, 3), dtype=scalar)
    mat44 = wp.types.matrix(shape=(4, 4), dtype=scalar)

    @wp.struct
    class Model:
        rot0: wp.array(dtype=mat33)  # [n] joint-origin rotation in the parent body frame
        pos0: wp.array(dtype=vec3)  # [n] joint-origin translation in the parent body frame
        axis: wp.array(dtype=vec3)  # [n] unit joint axis in the body frame
        mass: wp.array(dtype=scalar)  # [n]
        com: wp.array(dtype=vec3)  # [n] body frame
        inertia: wp.array(dtype=mat33)  # [n] about the COM, body frame
        damping: wp.array(dtype=scalar)  # [n]
        tau_lim: wp.array(dtype=scalar)  # [n]
        q_lo: wp.array(dtype=scalar)  # [n]
        q_hi: wp.array(dtype=scalar)  # [n]
        gravity: vec3  # base frame
        ee_rot: mat33  # end-effector pose in the last body frame
        ee_pos: vec3

    @wp.func
    def axis_rotation(a: vec3, angle: scalar) -> mat33:
        """Rodrigues: rotation by `angle` about the unit vector `a`."""
        c = wp.cos(angle)
        s = wp.sin(angle)
        one = scalar(1.0)
        eye = mat33(one, scalar(0.0), scalar(0.0), scalar(0.0), one, scalar(0.0), scalar(0.0), scalar(0.0), one)
        return c * eye + s * wp.skew(a) + (one - c) * wp.outer(a, a)

    @wp.func
    def dynamics_terms(model: Model, q: vecn, qd: vecn):
        """Mass matrix M [n, n] and bias b = c(q, qd) + g(q) [n] (see the module docstring)."""
        zero3 = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        one = scalar(1.0)
        R = mat33(one, scalar(0.0), scalar(0.0), scalar(0.0), one, scalar(0.0), scalar(0.0), scalar(0.0), one)
        p = zero3
        w = zero3
        wd = zero3
        ap = zero3  # acceleration of the current body's frame origin (qdd = 0)
        Z = matn3()  # row j: joint axis j, world
        P = matn3()  # row j: joint origin j, world
        M = matn()
        b = vecn()
        for i in range(wp.static(N)):
            Rj = R * model.rot0[i]
            p_new = p + R * model.pos0[i]
            z = Rj * model.axis[i]
            R_new = Rj * axis_rotation(model.axis[i], q[i])
            r = p_new - p
            ap = ap + wp.cross(wd, r) + wp.cross(w, wp.cross(w, r))
            wd = wd + wp.cross(w, z) * qd[i]
            w = w + z * qd[i]
            R = R_new
            p = p_new
            Z[i] = z
            P[i] = p
            c = p + R * model.com[i]
            rc = c - p
            ac = ap + wp.cross(wd, rc) + wp.cross(w, wp.cross(w, rc))
            Iw = R * model.inertia[i] * wp.transpose(R)
            m = model.mass[i]
            force = m * (ac - model.gravity)
            torque = Iw * wd + wp.cross(w, Iw * w)
            JvT = matn3()  # Jv_i transposed, rows j <= i
            JwT = matn3()
            for j in range(wp.static(N)):
                if j <= i:
                    JvT[j] = wp.cross(Z[j], c - P[j])
                    JwT[j] = Z[j]
            M = M + m * (JvT * wp.transpose(JvT)) + JwT * Iw * wp.transpose(JwT)
            b = b + JvT * force + JwT * torque
        return M, b

    @wp.func
    def potential_energy(model: Model, q: vecn) -> scalar:
        one = scalar(1.0)
        R = mat33(one, scalar(0.0), scalar(0.0), scalar(0.0), one, scalar(0.0), scalar(0.0), scalar(0.0), one)
        p = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        V = scalar(0.0)
        for i in range(wp.static(N)):
            p = p + R * model.pos0[i]
            R = R * model.rot0[i] * axis_rotation(model.axis[i], q[i])
            V = V - model.mass[i] * wp.dot(model.gravity, p + R * model.com[i])
        return V

    @wp.func
    def cholesky_factor(A: matn) -> matn:
        """Lower Cholesky factor L (A = L L^T) of a symmetric positive definite A."""
        L = matn()
        for i in range(wp.static(N)):
            for j in range(wp.static(N)):
                if j <= i:
                    s = A[i, j]
                    for k in range(wp.static(N)):
                        if k < j:
                            s = s - L[i, k] * L[j, k]
                    if j == i:
                        L[i, i] = wp.sqrt(s)
                    else:
                        L[i, j] = s / L[j, j]
        return L

    @wp.func
    def cholesky_subst(L: matn, rhs: vecn) -> vecn:
        """x = (L L^T)^{-1} rhs by forward and back substitution."""
        y = vecn()
        for i in range(wp.static(N)):
            s = rhs[i]
            for k in range(wp.static(N)):
                if k < i:
                    s = s - L[i, k] * y[k]
            y[i] = s / L[i, i]
        x = vecn()
        for ii in range(wp.static(N)):
            i = wp.static(N - 1) - ii
            s = y[i]
            for kk in range(wp.static(N)):
                k = wp.static(N - 1) - kk
                if k > i:
                    s = s - L[k, i] * x[k]
            x[i] = s / L[i, i]
        return x

    @wp.func
    def cholesky_solve(A: matn, rhs: vecn) -> vecn:
        """x = A^{-1} rhs for symmetric positive definite A; NaN when A is not (reported upstream)."""
        return cholesky_subst(cholesky_factor(A), rhs)

    @wp.func
    def substep(model: Model, q: vecn, qd: vecn, tau: vecn, h: scalar):
        """One semi-implicit Euler substep with implicit damping and joint-limit stops.

        (M + h D) (qd' - qd) = h (clip(tau) - b(q, qd) - D qd);  q' = q + h qd';
        then a joint past a limit is put on the limit and its velocity into the limit is removed.
        """
        M, b = dynamics_terms(model, q, qd)
        Dh = matn()
        rhs = vecn()
        for i in range(wp.static(N)):
            d = model.damping[i]
            Dh[i, i] = h * d
            lim = model.tau_lim[i]
            rhs[i] = h * (wp.clamp(tau[i], -lim, lim) - b[i] - d * qd[i])
        dv = cholesky_solve(M + Dh, rhs)
        q_new = vecn()
        qd_new = vecn()
        zero = scalar(0.0)
        for i in range(wp.static(N)):
            v = qd[i] + dv[i]
            qi = q[i] + h * v
            hi = model.q_hi[i]
            lo = model.q_lo[i]
            v = wp.where(qi > hi, wp.min(v, zero), v)
            v = wp.where(qi < lo, wp.max(v, zero), v)
            qi = wp.clamp(qi, lo, hi)
            q_new[i] = qi
            qd_new[i] = v
        return q_new, qd_new

    @wp.kernel(module=mod)
    def substep_kernel(
        model: Model,
        q: wp.array(dtype=vecn),
        qd: wp.array(dtype=vecn),
        tau: wp.array(dtype=vecn),
        h: scalar,
        q_out: wp.array(dtype=vecn),
        qd_out: wp.array(dtype=vecn),
    ):
        t = wp.tid()
        qn, vn = substep(model, q[t], qd[t], tau[t], h)
        q_out[t] = qn
        qd_out[t] = vn

    @wp.kernel(module=mod, enable_backward=False)
    def step_kernel(
        model: Model,
        q: wp.array(dtype=vecn),
        qd: wp.array(dtype=vecn),
        tau: wp.array(dtype=vecn),
        h: scalar,
        substeps: int,
        q_out: wp.array(dtype=vecn),
        qd_out: wp.array(dtype=vecn),
    ):
        """A whole control step in one launch (forward only: the substep loop is not replayed)."""
        t = wp.tid()
        qi = q[t]
        vi = qd[t]
        u = tau[t]
        for _s in range(substeps):
            qi, vi = substep(model, qi, vi, u, h)
        q_out[t] = qi
        qd_out[t] = vi

    @wp.kernel(module=mod, enable_backward=False)
    def rollout_kernel(
        model: Model,
        tau: wp.array2d(dtype=vecn),  # [B, T]
        h: scalar,
        substeps: int,
        horizon: int,
        q_traj: wp.array2d(dtype=vecn),  # [B, T + 1], row 0 holds q0 on entry
        qd_traj: wp.array2d(dtype=vecn),
    ):
        b = wp.tid()
        qi = q_traj[b, 0]
        vi = qd_traj[b, 0]
        for t in range(horizon):
            u = tau[b, t]
            for _s in range(substeps):
                qi, vi = substep(model, qi, vi, u, h)
            q_traj[b, t + 1] = qi
            qd_traj[b, t + 1] = vi

    @wp.kernel(module=mod, enable_backward=False)
    def terms_kernel(
        model: Model,
        q: wp.array(dtype=vecn),
        qd: wp.array(dtype=vecn),
        M_out: wp.array(dtype=matn),
        b_out: wp.array(dtype=vecn),
        energy_out: wp.array(dtype=scalar),
    ):
        t = wp.tid()
        M, b = dynamics_terms(model, q[t], qd[t])
        M_out[t] = M
        b_out[t] = b
        v = qd[t]
        energy_out[t] = scalar(0.5) * wp.dot(v, M * v) + potential_energy(model, q[t])

    @wp.func
    def ee_pose(model: Model, qt: vecn) -> mat44:
        """End-effector pose [4, 4] in the base frame (forward kinematics)."""
        one = scalar(1.0)
        R = mat33(one, scalar(0.0), scalar(0.0), scalar(0.0), one, scalar(0.0), scalar(0.0), scalar(0.0), one)
        p = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        for i in range(wp.static(N)):
            p = p + R * model.pos0[i]
            R = R * model.rot0[i] * axis_rotation(model.axis[i], qt[i])
        pe = p + R * model.ee_pos
        Re = R * model.ee_rot
        T = mat44()
        for r in range(3):
            for c in range(3):
                T[r, c] = Re[r, c]
            T[r, 3] = pe[r]
        T[3, 3] = one
        return T

    @wp.func
    def all_finite(v: vecn) -> bool:
        ok = True
        for i in range(wp.static(N)):
            ok = ok and wp.isfinite(v[i])
        return ok

    @wp.kernel(module=mod, enable_backward=False)
    def ee_pose_kernel(model: Model, q: wp.array(dtype=vecn), pose_out: wp.array(dtype=mat44)):
        t = wp.tid()
        pose_out[t] = ee_pose(model, q[t])

    @wp.kernel(module=mod, enable_backward=False)
    def closed_loop_step_kernel(
        model: Model,
        t: int,
        h: scalar,
        substeps: int,
        tau: wp.array2d(dtype=vecn),  # [T, B] time-major; row t written by the controller
        q_traj: wp.array2d(dtype=vecn),  # [T + 1, B]
        qd_traj: wp.array2d(dtype=vecn),
        pose_traj: wp.array2d(dtype=mat44),  # [T + 1, B] EE pose of q_traj
        fail_step: wp.array(dtype=int),  # [B], -1 while the element is alive
    ):
        """Control step t of a closed-loop rollout: integrate, then the EE pose of the new state
        (the controller's next input). An element whose torque or new state is non-finite records
        t in fail_step and is held at zero from then on."""
        b = wp.tid()
        u = tau[t, b]
        qi = q_traj[t, b]
        vi = qd_traj[t, b]
        ok = fail_step[b] < 0 and all_finite(u)
        if ok:
            for _s in range(substeps):
                qi, vi = substep(model, qi, vi, u, h)
            ok = all_finite(qi) and all_finite(vi)
        if not ok:
            if fail_step[b] < 0:
                fail_step[b] = t
            qi = vecn()
            vi = vecn()
        q_traj[t + 1, b] = qi
        qd_traj[t + 1, b] = vi
        pose_traj[t + 1, b] = ee_pose(model, qi)

    # ---------------------------------------------------------------- forward-mode linearization
    # A separate module: the kernels above keep their module hash (and their compiled cache).
    lin_mod = wp.get_module(f"physics_chain_lin_n{n}_{scalar.__name__}")
    NT = 3 * n  # tangent columns: d/dq (n), d/dqd (n), d/dtau (n)
    matnt = wp.types.matrix(shape=(n, NT), dtype=scalar)  # tangent of an n-vector, [n, 3n]
    vect = wp.types.vector(length=NT, dtype=scalar)  # one row of it

    @wp.func
    def inverse_dynamics_jacobians(model: Model, q: vecn, qd: vecn, qdd: vecn):
        """dID/dq and dID/dqd [n, n] of the inverse dynamics ID(q, qd, qdd) = M(q) qdd + b(q, qd)
        at fixed qdd, by forward-mode differentiation of recursive Newton-Euler along the 2n unit
        directions, the primal recursion shared by all of them.

        Newton-Euler in the world frame: the forward recursion of `dynamics_terms` with qdd gives
        the body forces f_i = m_i (a_i - gravity) and world-origin moments N_i = n_i + c_i x f_i;
        ID_j = z_j . (sum_{i>=j} N_i - p_j x sum_{i>=j} f_i). A q_k tangent rotates everything
        distal to joint k about z_k (a world rotation R has the tangent [z_k]x R for bodies i >= k,
        zero before), a qd_k tangent changes only velocities of bodies i >= k; so direction k is
        carried from body k on. Columns: the sum over i >= j of z_j . dN_i - (z_j x p_j) . df_i,
        accumulated body by body, plus (q directions) dz_j . mom_j - (z_j x dp_j) . F_j at the end."""
        zero3 = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        one = scalar(1.0)
        zero = scalar(0.0)
        R = mat33(one, zero, zero, zero, one, zero, zero, zero, one)
        p = zero3
        w = zero3
        wd = zero3
        ap = zero3
        Zs = matn3()  # z_j
        Ps = matn3()  # p_j
        ZPs = matn3()  # z_j x p_j
        Fs = matn3()  # f_i
        Ns = matn3()  # n_i + c_i x f_i
        # tangents of the current body, row k = direction k (q_k or qd_k)
        dPq = matn3()
        dWq = matn3()
        dWDq = matn3()
        dAPq = matn3()
        dWv = matn3()
        dWDv = matn3()
        dAPv = matn3()
        Jq = matn()
        Jqd = matn()
        for i in range(wp.static(N)):
            Rj = R * model.rot0[i]
            r = R * model.pos0[i]
            z = Rj * model.axis[i]
            R = Rj * axis_rotation(model.axis[i], q[i])
            p = p + r
            wpar = w  # parent's w, wd
            wdp = wd
            wxr = wp.cross(wpar, r)
            ap = ap + wp.cross(wdp, r) + wp.cross(wpar, wxr)
            wxz = wp.cross(wpar, z)
            wd = wdp + wxz * qd[i] + z * qdd[i]
            w = wpar + z * qd[i]
            rc = R * model.com[i]
            c = p + rc
            wxrc = wp.cross(w, rc)
            ac = ap + wp.cross(wd, rc) + wp.cross(w, wxrc)
            Iw = R * model.inertia[i] * wp.transpose(R)
            m = model.mass[i]
            f = m * (ac - model.gravity)
            Iww = Iw * w
            Iwwd = Iw * wd
            Zs[i] = z
            Ps[i] = p
            ZPs[i] = wp.cross(z, p)
            Fs[i] = f
            Ns[i] = Iwwd + wp.cross(w, Iww) + wp.cross(c, f)
            for k in range(wp.static(N)):
                if k <= i:
                    # ---- q_k: rotation about z_k (from body k on); Om = z_k, parent's Om zero at k == i
                    zk = Zs[k]
                    dw = zero3
                    dwd = zero3
                    dp = zero3
                    dap = zero3
                    if k < i:
                        dr = wp.cross(zk, r)
                        dz = wp.cross(zk, z)
                        dw0 = dWq[k]
                        dwd0 = dWDq[k]
                        dp = dPq[k] + dr
                        dap = dAPq[k] + wp.cross(dwd0, r) + wp.cross(wdp, dr) + wp.cross(dw0, wxr) + wp.cross(wpar, wp.cross(dw0, r) + wp.cross(wpar, dr))
                        dwd = dwd0 + (wp.cross(dw0, z) + wp.cross(wpar, dz)) * qd[i] + dz * qdd[i]
                        dw = dw0 + dz * qd[i]
                    dPq[k] = dp
                    dWq[k] = dw
                    dWDq[k] = dwd
                    dAPq[k] = dap
                    drc = wp.cross(zk, rc)
                    dc = dp + drc
                    dac = dap + wp.cross(dwd, rc) + wp.cross(wd, drc) + wp.cross(dw, wxrc) + wp.cross(w, wp.cross(dw, rc) + wp.cross(w, drc))
                    df = m * dac
                    dIww = wp.cross(zk, Iww) + Iw * (dw - wp.cross(zk, w))  # d(Iw w), dIw = [zk]x Iw - Iw [zk]x
                    dIwwd = wp.cross(zk, Iwwd) + Iw * (dwd - wp.cross(zk, wd))
                    dN = dIwwd + wp.cross(dw, Iww) + wp.cross(w, dIww) + wp.cross(dc, f) + wp.cross(c, df)
                    for j in range(wp.static(N)):
                        if j <= i:
                            Jq[j, k] = Jq[j, k] + wp.dot(Zs[j], dN) - wp.dot(ZPs[j], df)
                    # ---- qd_k: velocities only
                    vw = z  # k == i: d w_i / d qd_i = z_i, d wd_i / d qd_i = w_{i-1} x z_i
                    vwd = wxz
                    vap = zero3
                    if k < i:
                        vw0 = dWv[k]
                        vwd0 = dWDv[k]
                        vap = dAPv[k] + wp.cross(vwd0, r) + wp.cross(vw0, wxr) + wp.cross(wpar, wp.cross(vw0, r))
                        vwd = vwd0 + wp.cross(vw0, z) * qd[i]
                        vw = vw0
                    dWv[k] = vw
                    dWDv[k] = vwd
                    dAPv[k] = vap
                    vac = vap + wp.cross(vwd, rc) + wp.cross(vw, wxrc) + wp.cross(w, wp.cross(vw, rc))
                    vf = m * vac
                    vIww = Iw * vw
                    vN = Iw * vwd + wp.cross(vw, Iww) + wp.cross(w, vIww) + wp.cross(c, vf)
                    for j in range(wp.static(N)):
                        if j <= i:
                            Jqd[j, k] = Jqd[j, k] + wp.dot(Zs[j], vN) - wp.dot(ZPs[j], vf)
        # q directions k < j: the tangents of z_j, p_j against the moment and force sums
        F = zero3
        Nw = zero3
        for jj in range(wp.static(N)):
            j = wp.static(N - 1) - jj
            F = F + Fs[j]
            Nw = Nw + Ns[j]
            zj = Zs[j]
            pj = Ps[j]
            mom = Nw - wp.cross(pj, F)
            for k in range(wp.static(N)):
                if k < j:
                    zk = Zs[k]
                    dz = wp.cross(zk, zj)
                    dp = wp.cross(zk, pj - Ps[k])
                    Jq[j, k] = Jq[j, k] + wp.dot(dz, mom) - wp.dot(wp.cross(zj, dp), F)
        return Jq, Jqd

    @wp.func
    def cholesky_subst_rows(L: matn, Rhs: matnt) -> matnt:
        """X = (L L^T)^{-1} Rhs for the 3n right-hand sides (columns) of Rhs, row by row."""
        Y = matnt()
        for i in range(wp.static(N)):
            s = Rhs[i]
            for k in range(wp.static(N)):
                if k < i:
                    s = s - L[i, k] * Y[k]
            Y[i] = s / L[i, i]
        X = matnt()
        for ii in range(wp.static(N)):
            i = wp.static(N - 1) - ii
            s = Y[i]
            for kk in range(wp.static(N)):
                k = wp.static(N - 1) - kk
                if k > i:
                    s = s - L[k, i] * X[k]
            X[i] = s / L[i, i]
        return X

    @wp.func
    def substep_tangent(model: Model, q: vecn, qd: vecn, tau: vecn, h: scalar, Tq: matnt, Tqd: matnt):
        """`substep` and the forward-mode tangents Tq = dq/dz, Tqd = dqd/dz (z = [q0; qd0; tau]).

        Implicit differentiation of (M + h D) dv = h (clip(tau) - b - D qd), i.e. of
        M dv + h b + h D (dv + qd) = h clip(tau) at qdd = dv / h:
            (M + h D) d(dv) = h (d clip(tau) - D dqd - dID/dq dq - dID/dqd dqd),
        ID(q, qd, qdd) = M(q) qdd + b(q, qd). The clip, clamp and velocity stop pass or zero a
        tangent row exactly as Warp's adjoints of clamp/min/max/where route gradients (ties
        included), so the result equals the tape's reverse mode."""
        M, b = dynamics_terms(model, q, qd)
        Dh = matn()
        rhs = vecn()
        for i in range(wp.static(N)):
            d = model.damping[i]
            Dh[i, i] = h * d
            lim = model.tau_lim[i]
            rhs[i] = h * (wp.clamp(tau[i], -lim, lim) - b[i] - d * qd[i])
        L = cholesky_factor(M + Dh)
        dv = cholesky_subst(L, rhs)
        qdd = dv / h
        Jq, Jqd = inverse_dynamics_jacobians(model, q, qd, qdd)
        for i in range(wp.static(N)):
            Jqd[i, i] = Jqd[i, i] + model.damping[i]
        Rt = (-h) * (Jq * Tq + Jqd * Tqd)
        for i in range(wp.static(N)):
            lim = model.tau_lim[i]
            ti = tau[i]
            # d clamp(x, lo, hi)/dx = 1 for lo <= x < hi (Warp's adj_clamp routing)
            if ti >= -lim and ti < lim:
                Rt[i, wp.static(2 * N) + i] = Rt[i, wp.static(2 * N) + i] + h
        X = cholesky_subst_rows(L, Rt)
        q_new = vecn()
        qd_new = vecn()
        Tq_new = matnt()
        Tqd_new = matnt()
        zero = scalar(0.0)
        zrow = vect()
        for i in range(wp.static(N)):
            v = qd[i] + dv[i]
            qi = q[i] + h * v
            tv = Tqd[i] + X[i]
            tq = Tq[i] + h * tv
            hi = model.q_hi[i]
            lo = model.q_lo[i]
            keep_v = True
            if qi > hi:
                keep_v = v < zero  # d min(v, 0)/dv
            if qi < lo:
                keep_v = v > zero  # d max(v, 0)/dv
            keep_q = qi >= lo and qi < hi  # d clamp(qi, lo, hi)/dqi
            v = wp.where(qi > hi, wp.min(v, zero), v)
            v = wp.where(qi < lo, wp.max(v, zero), v)
            q_new[i] = wp.clamp(qi, lo, hi)
            qd_new[i] = v
            Tq_new[i] = wp.where(keep_q, tq, zrow)
            Tqd_new[i] = wp.where(keep_v, tv, zrow)
        return q_new, qd_new, Tq_new, Tqd_new

    @wp.kernel(module=lin_mod, enable_backward=False)
    def linearize_kernel(
        model: Model,
        q: wp.array(dtype=vecn),
        qd: wp.array(dtype=vecn),
        tau: wp.array(dtype=vecn),
        h: scalar,
        substeps: int,
        q_out: wp.array(dtype=vecn),
        qd_out: wp.array(dtype=vecn),
        J: wp.array3d(dtype=scalar),  # [B, 2n, 3n] = d[q'; qd'] / d[q; qd; tau]
    ):
        """A whole control step and its exact Jacobian by forward-mode tangents, one thread per
        element (the 3n tangent columns are carried through every substep)."""
        t = wp.tid()
        qi = q[t]
        vi = qd[t]
        u = tau[t]
        Tq = matnt()
        Tqd = matnt()
        for i in range(wp.static(N)):
            Tq[i, i] = scalar(1.0)
            Tqd[i, wp.static(N) + i] = scalar(1.0)
        for _s in range(substeps):
            qi, vi, Tq, Tqd = substep_tangent(model, qi, vi, u, h, Tq, Tqd)
        q_out[t] = qi
        qd_out[t] = vi
        for r in range(wp.static(N)):
            for c in range(wp.static(NT)):
                J[t, r, c] = Tq[r, c]
                J[t, wp.static(N) + r, c] = Tqd[r, c]

    return SimpleNamespace(
        n=n,
        scalar=scalar,
        vec3=vec3,
        mat33=mat33,
        vecn=vecn,
        matn=matn,
        mat44=mat44,
        Model=Model,
        substep=substep,  # the functions, for kernels built elsewhere (dgps.task.rollout_kernels)
        ee_pose=ee_pose,
        all_finite=all_finite,
        substep_kernel=substep_kernel,
        step_kernel=step_kernel,
        rollout_kernel=rollout_kernel,
        terms_kernel=terms_kernel,
        ee_pose_kernel=ee_pose_kernel,
        closed_loop_step_kernel=closed_loop_step_kernel,
        linearize_kernel=linearize_kernel,
    )
