"""Warp kernels for closed-loop rollouts with the reaching task's state features inside, and their
launch wrappers (`simulate_linear_gaussian`, `simulate_features`, `simulate_mlp`: checked torch
tensors in, `dgps.task.rollout_result.Rollouts` out), which `dgps.task.rollouts.KernelRollouts` runs.

The torch rollout loop (`dgps.task.rollouts.simulate`) spends most of each control step on small torch
ops: the features x = [q, qd, g, o] of the EE pose and the controller. Here the features are
computed next to the physics, so a rollout of a time-varying linear-Gaussian controller is one
launch for the whole horizon (`tvlg_rollout_kernel`, `simulate_linear_gaussian`), and a rollout of
the network needs one launch per step and the network's forward pass only (`features_step_kernel`,
`simulate_features`), or, for a ReLU network, one launch for the horizon (`build_mlp`, `simulate_mlp`).

The features are those of `ReachingTask._pose_features` (dgps/task/reaching.py), written again for Warp:
planar (p - p_target, yaw - yaw_target, p - p_obstacle, yaw) with the continuous yaw yaw0 + a.q,
or with wrap() of both yaw terms for the atan2 yaw (`ReachingTask.yaw`), or spatial
(p - p_target, log(R_target' R), p - p_obstacle, log(R)), or with `ReachingTask.rotation` =
"matrix" the entries of R_target' R - I and R - I in place of the two logs; tests/test_rollout_kernels.py checks
them against the torch functions, including rotations at and near pi.

Do not add `from __future__ import annotations` here: Warp reads the annotation objects.
"""
import functools
import hashlib
import math
from types import SimpleNamespace
from typing import Callable

import torch
import warp as wp

from dgps.task.rollout_result import Rollouts, masked
from physics import _kernels as physics_kernels

ActionFn = Callable[[int, torch.Tensor], torch.Tensor]


def _yaw_tag(yaw_line) -> str:
    """Module-name suffix of the planar yaw features: '' (wrapped) or a hash of the yaw line."""
    if yaw_line is None:
        return ""

    return "_yawu" + hashlib.sha1(repr(tuple(float(v) for v in yaw_line)).encode()).hexdigest()[:8]


@functools.lru_cache(maxsize=None)
def build(n: int, scalar, planar: bool, yaw_line: tuple | None = None,
          matrix: bool = False) -> SimpleNamespace:
    """Kernels for an n-joint chain in `scalar` with planar (p = 3) or spatial (p = 6; p = 12
    with `matrix`, `ReachingTask.rotation` = "matrix") pose features: dX = 2n + 2p, dU = n.
    yaw_line (planar): (yaw0, a_1..a_n) for the unwrapped EE yaw yaw0 + a.q
    (`ReachingTask.yaw_line`), None for the wrapped atan2 yaw."""
    phys = physics_kernels.build(n, scalar)
    N = n
    matrix = bool(matrix) and not planar
    P = 3 if planar else (12 if matrix else 6)
    G = 2 * N  # offset of the target features g in x
    O = 2 * N + P  # offset of the obstacle features o
    dX = 2 * N + 2 * P
    mod = wp.get_module(f"dgps_rollout_n{n}_{scalar.__name__}_{'planar' if planar else 'spatial'}"
                        f"{'_matrix' if matrix else ''}{_yaw_tag(yaw_line)}")
    unwrapped = planar and yaw_line is not None
    YAW0 = scalar(yaw_line[0]) if unwrapped else scalar(0.0)
    YAW_A = vecn_of(phys, yaw_line[1:]) if unwrapped else None
    vec3, mat33, mat44, vecn = phys.vec3, phys.mat33, phys.mat44, phys.vecn
    vecx = wp.types.vector(length=dX, dtype=scalar)
    matux = wp.types.matrix(shape=(N, dX), dtype=scalar)
    PI = scalar(math.pi)
    TWO_PI = scalar(2.0 * math.pi)
    substep, ee_pose, all_finite, Model = phys.substep, phys.ee_pose, phys.all_finite, phys.Model

    @wp.func
    def wrap_angle(a: scalar) -> scalar:
        """(-pi, pi], as dgps.task.reaching.wrap_angle."""
        return a - TWO_PI * wp.ceil((a - PI) / TWO_PI)

    @wp.func
    def rotation_log(R: mat33) -> vec3:
        """Rotation vector of R, the branches of dgps.task.reaching.rotation_log."""
        half = scalar(0.5)
        one = scalar(1.0)
        v = half * vec3(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1])  # sin(angle) axis
        c = wp.clamp(half * (R[0, 0] + R[1, 1] + R[2, 2] - one), -one, one)
        s2 = wp.dot(v, v)
        ang = wp.atan2(wp.sqrt(s2), c)
        out = v
        if c < scalar(-0.85):  # near pi: the axis from the symmetric part's largest diagonal entry
            omc = one - c
            B = half * (R + wp.transpose(R))
            k = int(0)
            dk = (B[0, 0] - c) / omc
            for i in range(1, 3):
                di = (B[i, i] - c) / omc
                if di > dk:
                    k = i
                    dk = di
            col = vec3()
            for i in range(3):
                bik = B[i, k]
                if i == k:
                    bik = bik - c
                col[i] = bik / omc
            axis = col / wp.sqrt(wp.max(dk, scalar(1e-300)))
            sign = one
            if wp.dot(axis, v) < scalar(0.0):
                sign = -one
            out = (sign * ang) * axis
        elif s2 < scalar(1e-12):
            out = (one + s2 / scalar(6.0)) * v
        else:
            out = (ang / wp.sqrt(s2)) * v
        return out

    @wp.func
    def features(q: vecn, qd: vecn, T: mat44, t_pos: vec3, t_rot_t: mat33, t_yaw: scalar,
                 o_pos: vec3) -> vecx:
        """x = [q, qd, g, o] of joint state (q, qd) with EE pose T; the target's position,
        transposed rotation and yaw, the obstacle's position."""
        x = vecx()
        for i in range(wp.static(N)):
            x[i] = q[i]
            x[N + i] = qd[i]
        if wp.static(unwrapped):  # the continuous yaw, as ReachingTask._pose_features
            yaw = YAW0 + wp.dot(YAW_A, q)
            x[G + 0] = T[0, 3] - t_pos[0]
            x[G + 1] = T[1, 3] - t_pos[1]
            x[G + 2] = yaw - t_yaw
            x[O + 0] = T[0, 3] - o_pos[0]
            x[O + 1] = T[1, 3] - o_pos[1]
            x[O + 2] = yaw
        elif wp.static(planar):
            yaw = wp.atan2(T[1, 0], T[0, 0])
            x[G + 0] = T[0, 3] - t_pos[0]
            x[G + 1] = T[1, 3] - t_pos[1]
            x[G + 2] = wrap_angle(yaw - t_yaw)
            x[O + 0] = T[0, 3] - o_pos[0]
            x[O + 1] = T[1, 3] - o_pos[1]
            x[O + 2] = wrap_angle(yaw)
        elif wp.static(matrix):  # the entries of R_t' R - I and R - I, row-major
            R = mat33(T[0, 0], T[0, 1], T[0, 2], T[1, 0], T[1, 1], T[1, 2], T[2, 0], T[2, 1], T[2, 2])
            Rg = t_rot_t * R
            for i in range(3):
                x[G + i] = T[i, 3] - t_pos[i]
                x[O + i] = T[i, 3] - o_pos[i]
                for j in range(3):
                    d = scalar(0.0)
                    if i == j:
                        d = scalar(1.0)
                    x[G + 3 + 3 * i + j] = Rg[i, j] - d
                    x[O + 3 + 3 * i + j] = R[i, j] - d
        else:
            R = mat33(T[0, 0], T[0, 1], T[0, 2], T[1, 0], T[1, 1], T[1, 2], T[2, 0], T[2, 1], T[2, 2])
            lg = rotation_log(t_rot_t * R)
            lo = rotation_log(R)
            for i in range(3):
                x[G + i] = T[i, 3] - t_pos[i]
                x[G + 3 + i] = lg[i]
                x[O + i] = T[i, 3] - o_pos[i]
                x[O + 3 + i] = lo[i]
        return x

    @wp.func
    def finite_x(x: vecx) -> bool:
        ok = bool(True)
        for i in range(wp.static(dX)):
            ok = ok and wp.isfinite(x[i])
        return ok

    @wp.func
    def advance(model: Model, q: vecn, qd: vecn, x: vecx, u: vecn, fail: int, t: int, h: scalar,
                substeps: int):
        """Control step t of a whole-horizon rollout: (q', qd', fail'). The first step whose x, u
        or new state is non-finite becomes `fail`; from then on the state is held at zero."""
        qi = q
        vi = qd
        f = fail
        if f < 0:
            ok = finite_x(x) and all_finite(u)
            if ok:
                for _s in range(substeps):
                    qi, vi = substep(model, qi, vi, u, h)
                ok = all_finite(qi) and all_finite(vi)
            if not ok:
                f = t
        if f >= 0:
            qi = vecn()
            vi = vecn()
        return qi, vi, f

    @wp.kernel(module=mod, enable_backward=False)
    def features_kernel(
        model: Model,
        q: wp.array(dtype=vecn),
        qd: wp.array(dtype=vecn),
        t_pos: wp.array(dtype=vec3),
        t_rot_t: wp.array(dtype=mat33),
        t_yaw: wp.array(dtype=scalar),
        o_pos: wp.array(dtype=vec3),
        x_out: wp.array(dtype=vecx),
    ):
        b = wp.tid()
        x_out[b] = features(q[b], qd[b], ee_pose(model, q[b]), t_pos[b], t_rot_t[b], t_yaw[b], o_pos[b])

    @wp.kernel(module=mod, enable_backward=False)
    def tvlg_rollout_kernel(
        model: Model,
        h: scalar,
        substeps: int,
        horizon: int,
        K: wp.array2d(dtype=matux),  # [B, T]
        offset: wp.array2d(dtype=vecn),  # [B, T]: k_t + chol(C_t) noise_t
        t_pos: wp.array(dtype=vec3),  # [B]
        t_rot_t: wp.array(dtype=mat33),
        t_yaw: wp.array(dtype=scalar),
        o_pos: wp.array(dtype=vec3),
        q_traj: wp.array2d(dtype=vecn),  # [B, T + 1], row 0 holds q0 on entry
        qd_traj: wp.array2d(dtype=vecn),
        x_traj: wp.array2d(dtype=vecx),  # [B, T]
        u_traj: wp.array2d(dtype=vecn),
        fail_step: wp.array(dtype=int),  # [B], -1 on entry
    ):
        """A whole rollout of u_t = K_t x_t + offset_t, one thread per element. The step at which
        x, u or the new state is first non-finite goes to fail_step; from then on the element is
        held at zero state (its rows are masked by the caller, as for the torch loop)."""
        b = wp.tid()
        qi = q_traj[b, 0]
        vi = qd_traj[b, 0]
        tp = t_pos[b]
        tr = t_rot_t[b]
        ty = t_yaw[b]
        op = o_pos[b]
        fail = int(-1)
        for t in range(horizon):
            x = features(qi, vi, ee_pose(model, qi), tp, tr, ty, op)
            u = K[b, t] * x + offset[b, t]
            qi, vi, fail = advance(model, qi, vi, x, u, fail, t, h, substeps)
            x_traj[b, t] = x
            u_traj[b, t] = u
            q_traj[b, t + 1] = qi
            qd_traj[b, t + 1] = vi
        fail_step[b] = fail

    @wp.kernel(module=mod, enable_backward=False)
    def features_step_kernel(
        model: Model,
        t: int,
        h: scalar,
        substeps: int,
        tau: wp.array2d(dtype=vecn),  # [T, B] time-major; row t written by the controller
        t_pos: wp.array(dtype=vec3),
        t_rot_t: wp.array(dtype=mat33),
        t_yaw: wp.array(dtype=scalar),
        o_pos: wp.array(dtype=vec3),
        q_traj: wp.array2d(dtype=vecn),  # [T + 1, B]
        qd_traj: wp.array2d(dtype=vecn),
        x_traj: wp.array2d(dtype=vecx),  # [T + 1, B]: features of each state (row T unused by rollouts)
        fail_step: wp.array(dtype=int),  # [B], -1 while the element is alive
    ):
        """Control step t of a closed-loop rollout whose controller is outside (the network):
        integrate, then the features of the new state (its next input)."""
        b = wp.tid()
        u = tau[t, b]
        qi = q_traj[t, b]
        vi = qd_traj[t, b]
        ok = fail_step[b] < 0 and all_finite(u) and finite_x(x_traj[t, b])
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
        x_traj[t + 1, b] = features(qi, vi, ee_pose(model, qi), t_pos[b], t_rot_t[b], t_yaw[b], o_pos[b])

    return SimpleNamespace(phys=phys, dX=dX, vecx=vecx, matux=matux, rotation_log=rotation_log,
                           features=features, finite_x=finite_x, advance=advance,
                           features_kernel=features_kernel, tvlg_rollout_kernel=tvlg_rollout_kernel,
                           features_step_kernel=features_step_kernel)


MAX_LAYERS = 5  # linear layers of the network kernel (four hidden layers)


def vecn_of(phys, values) -> object:
    """A Warp vector of the chain's length, captured as a constant by the kernels' functions."""
    return phys.vecn(*(phys.scalar(float(v)) for v in values))


@functools.lru_cache(maxsize=None)
def build_mlp(n: int, scalar, planar: bool, widths: tuple, yaw_line: tuple | None = None,
              matrix: bool = False) -> SimpleNamespace:
    """The closed loop of a ReLU network (`dgps.policy.network.GlobalPolicy`: standardized input, float32
    weights) in one launch: widths = (dX, hidden..., n), at most MAX_LAYERS linear layers."""
    base = build(n, scalar, planar, yaw_line, matrix)
    L = len(widths) - 1
    if not 1 <= L <= MAX_LAYERS or widths[0] != base.dX or widths[-1] != n:
        raise ValueError(f"widths: expected (dX = {base.dX}, hidden..., n = {n}) with 1 to {MAX_LAYERS} "
                         f"linear layers, got {widths}")
    N, dX = n, base.dX
    phys = base.phys
    vecn, vec3, mat33, Model = phys.vecn, phys.vec3, phys.mat33, phys.Model
    vecx = base.vecx
    f32 = wp.float32
    vecw = wp.types.vector(length=max(widths), dtype=f32)
    name = "x".join(str(w) for w in widths)
    mod = wp.get_module(f"dgps_mlp_n{n}_{scalar.__name__}_{'planar' if planar else 'spatial'}_{name}"
                        f"{_yaw_tag(yaw_line)}")
    ee_pose, features, advance = phys.ee_pose, base.features, base.advance

    def make_dense(n_in: int, n_out: int, relu: bool):
        """W h + b (then ReLU, which keeps a NaN as torch.relu does), summed over j in order;
        both loops unrolled (static sizes): constant indices, no loop overhead."""

        @wp.func
        def dense(W: wp.array2d(dtype=f32), b: wp.array(dtype=f32), h: vecw) -> vecw:
            out = vecw()
            for i in range(wp.static(n_out)):
                acc = f32(0.0)
                for j in range(wp.static(n_in)):
                    acc = acc + W[i, j] * h[j]
                acc = acc + b[i]
                if wp.static(relu):
                    if acc < f32(0.0):
                        acc = f32(0.0)
                out[i] = acc
            return out

        return dense

    layer = [make_dense(widths[i], widths[i + 1], i < L - 1) for i in range(L)]
    d0, d1, d2, d3, d4 = layer + [layer[0]] * (MAX_LAYERS - L)  # unused ones never called

    @wp.kernel(module=mod, enable_backward=False)
    def mlp_rollout_kernel(
        model: Model,
        h: phys.scalar,
        substeps: int,
        horizon: int,
        t_pos: wp.array(dtype=vec3),  # [B]
        t_rot_t: wp.array(dtype=mat33),
        t_yaw: wp.array(dtype=phys.scalar),
        o_pos: wp.array(dtype=vec3),
        x_mean: wp.array(dtype=f32),  # [dX]
        x_std: wp.array(dtype=f32),
        W0: wp.array2d(dtype=f32), b0: wp.array(dtype=f32),  # layer l: [w_{l+1}, w_l], [w_{l+1}]
        W1: wp.array2d(dtype=f32), b1: wp.array(dtype=f32),  # (unused layers: any 1x1 array)
        W2: wp.array2d(dtype=f32), b2: wp.array(dtype=f32),
        W3: wp.array2d(dtype=f32), b3: wp.array(dtype=f32),
        W4: wp.array2d(dtype=f32), b4: wp.array(dtype=f32),
        q_traj: wp.array2d(dtype=vecn),  # [B, T + 1], row 0 holds q0 on entry
        qd_traj: wp.array2d(dtype=vecn),
        x_traj: wp.array2d(dtype=vecx),  # [B, T]
        u_traj: wp.array2d(dtype=vecn),
        fail_step: wp.array(dtype=int),  # [B], -1 on entry
    ):
        """A whole rollout of u_t = net(x_t), one thread per element; failures as in
        `tvlg_rollout_kernel`."""
        b = wp.tid()
        qi = q_traj[b, 0]
        vi = qd_traj[b, 0]
        tp = t_pos[b]
        tr = t_rot_t[b]
        ty = t_yaw[b]
        op = o_pos[b]
        fail = int(-1)
        for t in range(horizon):
            x = features(qi, vi, ee_pose(model, qi), tp, tr, ty, op)
            a = vecw()
            for j in range(wp.static(dX)):
                a[j] = (f32(x[j]) - x_mean[j]) / x_std[j]
            a = d0(W0, b0, a)
            if wp.static(L > 1):
                a = d1(W1, b1, a)
            if wp.static(L > 2):
                a = d2(W2, b2, a)
            if wp.static(L > 3):
                a = d3(W3, b3, a)
            if wp.static(L > 4):
                a = d4(W4, b4, a)
            u = vecn()
            for i in range(wp.static(N)):
                u[i] = phys.scalar(a[i])
            qi, vi, fail = advance(model, qi, vi, x, u, fail, t, h, substeps)
            x_traj[b, t] = x
            u_traj[b, t] = u
            q_traj[b, t + 1] = qi
            qd_traj[b, t + 1] = vi
        fail_step[b] = fail

    return SimpleNamespace(base=base, widths=tuple(widths), mlp_rollout_kernel=mlp_rollout_kernel)


# ----------------------------------------------------------------------------------------------
# the launch wrappers: checked torch tensors in, `Rollouts` out
# ----------------------------------------------------------------------------------------------
def _frames_wp(sim, frames: dict, B: int):
    """The Warp arrays of `ReachingTask.feature_frames` (checked against the batch and the sim)."""
    k = sim.kernels
    shapes = {"target_pos": (B, 3), "target_rot_t": (B, 3, 3), "target_yaw": (B,), "obstacle_pos": (B, 3)}
    types = {"target_pos": k.vec3, "target_rot_t": k.mat33, "target_yaw": k.scalar, "obstacle_pos": k.vec3}
    out = []
    for name, shape in shapes.items():
        t = frames[name]
        if tuple(t.shape) != shape:
            raise ValueError(f"frames[{name!r}]: expected shape {list(shape)}, got {list(t.shape)}")
        t = t.to(sim.device, sim.dtype).contiguous()
        out.append((t, wp.from_torch(t, dtype=types[name])))
    return out


def _checked_start(sim, q0: torch.Tensor, qd0: torch.Tensor, horizon=None):
    """q0, qd0 [B, n] validated by the simulator (dtype, device, shape, finite); horizon, if
    given, an int >= 1. Returns (q0, qd0, B, n)."""
    q0 = sim.check_state("q0", q0)
    qd0 = sim.check_state("qd0", qd0, q0.shape[0])
    if horizon is not None and not (isinstance(horizon, int) and horizon >= 1):
        raise ValueError(f"horizon: must be an int >= 1, got {horizon!r}")
    return q0, qd0, q0.shape[0], q0.shape[1]


def _whole_horizon_buffers(q0, qd0, T: int, dX: int):
    """Outputs of a whole-horizon rollout kernel: q, qd [B, T+1, n] (row 0 = q0, qd0), x [B, T, dX],
    u [B, T, n], fail [B] int32 (-1)."""
    B, n = q0.shape
    q = q0.new_empty(B, T + 1, n)
    qd = q0.new_empty(B, T + 1, n)
    q[:, 0], qd[:, 0] = q0, qd0
    fail = torch.full((B,), -1, dtype=torch.int32, device=q0.device)
    return q, qd, q0.new_empty(B, T, dX), q0.new_empty(B, T, n), fail


def _kernels(sim, frames: dict):
    return build(sim.n, sim.warp_scalar, bool(frames["planar"]), frames.get("yaw_line"),
                 frames.get("rotation", "log") == "matrix")


def simulate_linear_gaussian(sim, frames: dict, q0: torch.Tensor, qd0: torch.Tensor, K: torch.Tensor,
                             offset: torch.Tensor) -> Rollouts:
    """`dgps.task.rollouts.simulate` of u_t = K_t x_t + offset_t with the reaching task's features,
    in one Warp launch for the whole horizon (`tvlg_rollout_kernel`): no torch op per step. The
    same rollouts as `simulate` with `task.pose_state_fn` and `dgps.task.sampling.linear_gaussian_action`
    (to rounding: the features and K_t x_t are summed in another order), the same failure flags
    and masked rows.

    frames: `ReachingTask.feature_frames` of the B elements; q0, qd0 [B, n]; K [B, T, n, dX];
    offset [B, T, n] (k_t + chol(C_t) noise_t)."""
    q0, qd0, B, n = _checked_start(sim, q0, qd0)
    kern = _kernels(sim, frames)
    dX = kern.dX
    if K.dim() != 4 or tuple(K.shape[::2]) != (B, n) or K.shape[3] != dX \
            or tuple(offset.shape) != (B, K.shape[1], n):
        raise ValueError(f"K, offset: expected [B, T, n, dX] = [{B}, T, {n}, {dX}] and [{B}, T, {n}], got "
                         f"{list(K.shape)} and {list(offset.shape)}")
    T = K.shape[1]
    K = K.to(sim.device, sim.dtype).contiguous()
    offset = offset.to(sim.device, sim.dtype).contiguous()
    q, qd, x, u, fail = _whole_horizon_buffers(q0, qd0, T, dX)
    fr = _frames_wp(sim, frames, B)
    vec = sim.kernels.vecn
    with sim.stream():
        wp.launch(kern.tvlg_rollout_kernel, dim=B,
                  inputs=[sim.warp_model, sim.kernels.scalar(sim.h), sim.substeps, T,
                          wp.from_torch(K, dtype=kern.matux), wp.from_torch(offset, dtype=vec), *(w for _, w in fr)],
                  outputs=[wp.from_torch(q, dtype=vec), wp.from_torch(qd, dtype=vec),
                           wp.from_torch(x, dtype=kern.vecx), wp.from_torch(u, dtype=vec), wp.from_torch(fail)],
                  device=sim.warp_device)
    return masked(x, u, q, qd, fail.long())


def simulate_features(sim, frames: dict, q0: torch.Tensor, qd0: torch.Tensor, horizon: int,
                      action: ActionFn) -> Rollouts:
    """`dgps.task.rollouts.simulate` with the reaching task's features computed in the step's Warp launch: per step
    only action(t, x [B, dX]) -> u [B, n] runs in torch (the global policy's forward pass). The
    same rollouts as `simulate` with `task.pose_state_fn` (to rounding), flags and masked rows."""
    q0, qd0, B, n = _checked_start(sim, q0, qd0, horizon)
    kern = _kernels(sim, frames)
    T, vec = horizon, sim.kernels.vecn
    q_tm = q0.new_empty(T + 1, B, n)
    qd_tm = q0.new_empty(T + 1, B, n)
    x_tm = q0.new_empty(T + 1, B, kern.dX)
    u_tm = q0.new_zeros(T, B, n)
    q_tm[0], qd_tm[0] = q0, qd0
    fail = torch.full((B,), -1, dtype=torch.int32, device=sim.device)
    fr = [w for _, w in _frames_wp(sim, frames, B)]
    with sim.stream():
        wp.launch(kern.features_kernel, dim=B,
                  inputs=[sim.warp_model, wp.from_torch(q0, dtype=vec), wp.from_torch(qd0, dtype=vec), *fr],
                  outputs=[wp.from_torch(x_tm[0], dtype=kern.vecx)], device=sim.warp_device)
        cmd = wp.launch(kern.features_step_kernel, dim=B,
                        inputs=[sim.warp_model, 0, sim.kernels.scalar(sim.h), sim.substeps,
                                wp.from_torch(u_tm, dtype=vec), *fr],
                        outputs=[wp.from_torch(q_tm, dtype=vec), wp.from_torch(qd_tm, dtype=vec),
                                 wp.from_torch(x_tm, dtype=kern.vecx), wp.from_torch(fail)],
                        device=sim.warp_device, record_cmd=True)
        for t in range(T):
            u = action(t, x_tm[t])
            if t == 0 and (not isinstance(u, torch.Tensor) or tuple(u.shape) != (B, n)):
                raise ValueError(f"action output must be a tensor [B, n] = [{B}, {n}], got "
                                 f"{getattr(u, 'shape', type(u).__name__)}")
            u_tm[t].copy_(u)
            cmd.set_param_by_name("t", t)
            cmd.launch()
    t_major = lambda a: a.transpose(0, 1).contiguous()  # noqa: E731
    return masked(t_major(x_tm[:T]), t_major(u_tm), t_major(q_tm), t_major(qd_tm), fail.long())


def simulate_mlp(sim, frames: dict, q0: torch.Tensor, qd0: torch.Tensor, horizon: int,
                 layers: list[tuple[torch.Tensor, torch.Tensor]], x_mean: torch.Tensor,
                 x_std: torch.Tensor) -> Rollouts:
    """`dgps.task.rollouts.simulate` of u_t = net(x_t) for a ReLU network in float32, in one Warp
    launch for the whole horizon (`build_mlp`): net(x) = L_k(relu(... relu(L_1((x - x_mean) /
    x_std)))), layers = [(W [out, in], b [out]), ...] as in torch's Linear, the input rounded to
    float32 and the output widened to the sim's dtype, as `GlobalPolicy.forward` then `.to()`.
    The same rollouts as `simulate_features` with that network to float32 rounding (the kernel
    sums each product in order, torch's matrix product in its own blocks)."""
    q0, qd0, B, n = _checked_start(sim, q0, qd0, horizon)
    if not 1 <= len(layers) <= MAX_LAYERS:
        raise ValueError(f"layers: expected 1 to {MAX_LAYERS} (W, b) pairs, got {len(layers)}")
    widths = [layers[0][0].shape[1]] + [W.shape[0] for W, _ in layers]
    for i, (W, b) in enumerate(layers):
        if W.dim() != 2 or W.shape[1] != widths[i] or tuple(b.shape) != (W.shape[0],):
            raise ValueError(f"layers[{i}]: expected W [out, {widths[i]}] and b [out], got "
                             f"{list(W.shape)} and {list(b.shape)}")
    kern = build_mlp(n, sim.warp_scalar, bool(frames["planar"]), tuple(widths), frames.get("yaw_line"),
                     frames.get("rotation", "log") == "matrix")
    dX = kern.base.dX
    if tuple(x_mean.shape) != (dX,) or tuple(x_std.shape) != (dX,):
        raise ValueError(f"x_mean, x_std: expected [{dX}], got {list(x_mean.shape)} and {list(x_std.shape)}")
    f32 = lambda t: t.detach().to(sim.device, torch.float32).contiguous()  # noqa: E731
    args = [f32(x_mean), f32(x_std)]
    dummy = torch.zeros(1, 1, dtype=torch.float32, device=sim.device)
    for i in range(MAX_LAYERS):
        W, b = layers[i] if i < len(layers) else (dummy, dummy[0])
        args += [f32(W), f32(b)]
    T, vec = horizon, sim.kernels.vecn
    q, qd, x, u, fail = _whole_horizon_buffers(q0, qd0, T, dX)
    with sim.stream():
        wp.launch(kern.mlp_rollout_kernel, dim=B,
                  inputs=[sim.warp_model, sim.kernels.scalar(sim.h), sim.substeps, T,
                          *(w for _, w in _frames_wp(sim, frames, B)), *(wp.from_torch(a) for a in args)],
                  outputs=[wp.from_torch(q, dtype=vec), wp.from_torch(qd, dtype=vec),
                           wp.from_torch(x, dtype=kern.base.vecx), wp.from_torch(u, dtype=vec),
                           wp.from_torch(fail)],
                  device=sim.warp_device)
    return masked(x, u, q, qd, fail.long())
