"""Batched rollouts of controllers through the simulator (Algorithm 1, step 3, and evaluation).

All M*N trajectories advance together. The loop's paths run the reaching task's features and the
controller inside Warp (dgps/task/rollout_kernels.py): `simulate_linear_gaussian` (local controllers)
and `simulate_mlp` (the global policy's ReLU network) in one launch for the whole horizon,
`simulate_features` with any torch controller per step. `simulate` (any features, any
controller, the simulator's closed loop) and `rollout` (step by step) are their references.
A trajectory whose state becomes non-finite is frozen (its later states are held at zero so the
rest of the batch is unaffected), flagged in `finite`, and excluded downstream.
"""
from __future__ import annotations

import logging
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable

import torch

log = logging.getLogger(__name__)

# fn(t) at every control step t of every rollout, while an `observe_steps` block runs (else None)
_STEP_OBSERVER: "Callable[[int], None] | None" = None


@contextmanager
def observe_steps(fn: "Callable[[int], None]"):
    """Call fn(t) at every control step t of every rollout inside the block (`dgps.run.runner.run`
    passes its observer's `step`; the whole-horizon kernels call it for every t before their launch)."""
    global _STEP_OBSERVER
    old, _STEP_OBSERVER = _STEP_OBSERVER, fn
    try:
        yield
    finally:
        _STEP_OBSERVER = old

StepFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
StateFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
ActionFn = Callable[[int, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class Rollouts:
    """x [B, T, dX], u [B, T, dU], q/qd [B, T+1, n] (joint state before each step and after the last),
    finite [B] bool (False if the simulation went non-finite), fail_step [B] long (the control step
    at which it went non-finite, -1 if it never did)."""

    x: torch.Tensor
    u: torch.Tensor
    q: torch.Tensor
    qd: torch.Tensor
    finite: torch.Tensor
    fail_step: torch.Tensor | None = None

    def failures(self) -> list[tuple[int, int, str]]:
        """(batch index, step, reason) of every failed trajectory, for the log."""
        if self.fail_step is None:
            return [(int(b), -1, "non-finite") for b in torch.nonzero(~self.finite).flatten().tolist()]
        out = []
        for b in torch.nonzero(~self.finite).flatten().tolist():
            out.append((b, int(self.fail_step[b]), "non-finite state or action"))
        return out


def rollout(step: StepFn, state: StateFn, q0: torch.Tensor, qd0: torch.Tensor, horizon: int,
            action: ActionFn) -> Rollouts:
    """Run `horizon` control steps. q0, qd0 [B, n]; action(t, x [B, dX]) -> u [B, dU].

    The step-by-step reference for any `step`/`state` pair; the loop itself runs `simulate`
    (the simulator's closed loop), which tests/test_sampling.py checks against this."""
    if q0.dim() != 2 or tuple(qd0.shape) != tuple(q0.shape):
        raise ValueError(f"q0, qd0: expected two tensors of shape [B, n], got {list(q0.shape)} and {list(qd0.shape)}")
    if horizon < 1:
        raise ValueError(f"horizon: must be >= 1, got {horizon}")
    B, n = q0.shape
    q, qd = q0.clone(), qd0.clone()
    finite = torch.ones(B, dtype=torch.bool, device=q0.device)
    fail_step = torch.full((B,), -1, dtype=torch.long, device=q0.device)
    qs, qds, xs, us = [q], [qd], [], []
    for t in range(horizon):
        if _STEP_OBSERVER is not None:  # the run's observer (dgps.run.runner.RunObserver.step)
            _STEP_OBSERVER(t)
        x = state(q, qd)
        u = action(t, x)
        ok = torch.isfinite(x).all(-1) & torch.isfinite(u).all(-1)
        if not bool(ok.all()):
            if bool((finite & ~ok).any()):
                log.warning("rollout: %d trajectories had a non-finite state or action at step %d; they are "
                            "excluded", int((finite & ~ok).sum()), t)
            fail_step = torch.where(finite & ~ok, torch.full_like(fail_step, t), fail_step)
            finite &= ok
            x = torch.where(finite[:, None], x, torch.zeros_like(x))
            u = torch.where(finite[:, None], u, torch.zeros_like(u))
        q, qd = step(torch.where(finite[:, None], q, torch.zeros_like(q)),
                     torch.where(finite[:, None], qd, torch.zeros_like(qd)), u)
        ok = torch.isfinite(q).all(-1) & torch.isfinite(qd).all(-1)
        if not bool(ok.all()):
            newly = finite & ~ok
            log.warning("rollout: %d trajectories went non-finite at step %d; they are excluded",
                        int(newly.sum()), t)
            fail_step = torch.where(newly, torch.full_like(fail_step, t), fail_step)
            finite &= ok
        q = torch.where(finite[:, None], q, torch.zeros_like(q))
        qd = torch.where(finite[:, None], qd, torch.zeros_like(qd))
        xs.append(x)
        us.append(u)
        qs.append(q)
        qds.append(qd)
    return Rollouts(torch.stack(xs, 1), torch.stack(us, 1), torch.stack(qs, 1), torch.stack(qds, 1), finite,
                    fail_step)


FeatureFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def simulate(sim, features: FeatureFn, q0: torch.Tensor, qd0: torch.Tensor, horizon: int,
             action: ActionFn) -> Rollouts:
    """`rollout` through the simulator's closed loop (`physics.ArmDynamics.closed_loop`): one
    Warp launch per step, which also computes the next EE pose, and no host synchronization
    inside the loop. Finite trajectories equal `rollout`'s with `sim.step` (tests/test_sampling.py);
    a trajectory that goes non-finite is flagged with its step, and its rows from that step on
    are zeros.

    features(q, qd, pose) -> x [B, dX] (e.g. `ReachingTask.state_from_pose`); action(t, x) -> u [B, dU].
    """
    if q0.dim() != 2 or tuple(qd0.shape) != tuple(q0.shape):
        raise ValueError(f"q0, qd0: expected two tensors of shape [B, n], got {list(q0.shape)} and {list(qd0.shape)}")
    if horizon < 1:
        raise ValueError(f"horizon: must be >= 1, got {horizon}")
    xs, us = [], []

    def controller(t, q, qd, pose):
        if _STEP_OBSERVER is not None:  # the run's observer (dgps.run.runner.RunObserver.step)
            _STEP_OBSERVER(t)
        x = features(q, qd, pose)
        u = action(t, x)
        xs.append(x)
        us.append(u)
        return u

    out = sim.closed_loop(q0, qd0, horizon, controller)
    return _masked(torch.stack(xs, 1), torch.stack(us, 1), out["q"], out["qd"], out["fail_step"])


def _masked(x, u, q, qd, kernel_fail) -> Rollouts:
    """Rollouts with each trajectory's rows zeroed from its first non-finite step on: the
    kernel's (torque or new state) or the first non-finite x or u."""
    B, T = x.shape[:2]
    # the kernel sees the torques and the state; a non-finite feature counts too
    steps = torch.arange(T, device=x.device)
    bad_xu = ~(torch.isfinite(x).all(-1) & torch.isfinite(u).all(-1))  # [B, T]
    first_xu = torch.where(bad_xu, steps, T).amin(1)
    fail = torch.where(kernel_fail >= 0, kernel_fail, T).minimum(first_xu)
    finite = fail >= T
    if not bool(finite.all()):
        log.warning("rollout: %d trajectories went non-finite (first at step %d); they are excluded",
                    int((~finite).sum()), int(fail.min()))
        dead = steps[None] >= fail[:, None]  # [B, T]
        x = torch.where(dead[..., None], 0.0, x)
        u = torch.where(dead[..., None], 0.0, u)
        dead_q = torch.cat([torch.zeros_like(dead[:, :1]), dead], 1)  # row t + 1 follows step t
        q = torch.where(dead_q[..., None], 0.0, q)
        qd = torch.where(dead_q[..., None], 0.0, qd)
    fail_step = torch.where(finite, -1, fail)
    return Rollouts(x, u, q, qd, finite, fail_step)


def _frames_wp(sim, frames: dict, B: int):
    """The Warp arrays of `ReachingTask.feature_frames` (checked against the batch and the sim)."""
    import warp as wp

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
    from dgps.task.rollout_kernels import build  # local: imports warp

    return build(sim.n, sim.warp_scalar, bool(frames["planar"]), frames.get("yaw_line"),
                 frames.get("rotation", "log") == "matrix")


def simulate_linear_gaussian(sim, frames: dict, q0: torch.Tensor, qd0: torch.Tensor, K: torch.Tensor,
                             offset: torch.Tensor) -> Rollouts:
    """`simulate` of u_t = K_t x_t + offset_t with the reaching task's features, in one Warp launch
    for the whole horizon (dgps.task.rollout_kernels): no torch op per step. The same rollouts as
    `simulate` with `task.pose_state_fn` and `linear_gaussian_action` (to rounding: the features
    and K_t x_t are summed in another order), the same failure flags and masked rows.

    frames: `ReachingTask.feature_frames` of the B elements; q0, qd0 [B, n]; K [B, T, n, dX];
    offset [B, T, n] (k_t + chol(C_t) noise_t)."""
    import warp as wp

    q0, qd0, B, n = _checked_start(sim, q0, qd0)
    kern = _kernels(sim, frames)
    dX = kern.dX
    if K.dim() != 4 or tuple(K.shape[::2]) != (B, n) or K.shape[3] != dX \
            or tuple(offset.shape) != (B, K.shape[1], n):
        raise ValueError(f"K, offset: expected [B, T, n, dX] = [{B}, T, {n}, {dX}] and [{B}, T, {n}], got "
                         f"{list(K.shape)} and {list(offset.shape)}")
    T = K.shape[1]
    if _STEP_OBSERVER is not None:  # the horizon is one launch: the observer sees every step first
        for t in range(T):
            _STEP_OBSERVER(t)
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
    return _masked(x, u, q, qd, fail.long())


def simulate_features(sim, frames: dict, q0: torch.Tensor, qd0: torch.Tensor, horizon: int,
                      action: ActionFn) -> Rollouts:
    """`simulate` with the reaching task's features computed in the step's Warp launch: per step
    only action(t, x [B, dX]) -> u [B, n] runs in torch (the global policy's forward pass). The
    same rollouts as `simulate` with `task.pose_state_fn` (to rounding), flags and masked rows."""
    import warp as wp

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
            if _STEP_OBSERVER is not None:
                _STEP_OBSERVER(t)
            u = action(t, x_tm[t])
            if t == 0 and (not isinstance(u, torch.Tensor) or tuple(u.shape) != (B, n)):
                raise ValueError(f"action output must be a tensor [B, n] = [{B}, {n}], got "
                                 f"{getattr(u, 'shape', type(u).__name__)}")
            u_tm[t].copy_(u)
            cmd.set_param_by_name("t", t)
            cmd.launch()
    t_major = lambda a: a.transpose(0, 1).contiguous()  # noqa: E731
    return _masked(t_major(x_tm[:T]), t_major(u_tm), t_major(q_tm), t_major(qd_tm), fail.long())


def simulate_mlp(sim, frames: dict, q0: torch.Tensor, qd0: torch.Tensor, horizon: int,
                 layers: list[tuple[torch.Tensor, torch.Tensor]], x_mean: torch.Tensor,
                 x_std: torch.Tensor) -> Rollouts:
    """`simulate` of u_t = net(x_t) for a ReLU network in float32, in one Warp launch for the
    whole horizon (`rollout_kernels.build_mlp`): net(x) = L_k(relu(... relu(L_1((x - x_mean) /
    x_std)))), layers = [(W [out, in], b [out]), ...] as in torch's Linear, the input rounded to
    float32 and the output widened to the sim's dtype, as `GlobalPolicy.forward` then `.to()`.
    The same rollouts as `simulate_features` with that network to float32 rounding (the kernel
    sums each product in order, torch's matrix product in its own blocks)."""
    import warp as wp

    from dgps.task.rollout_kernels import MAX_LAYERS, build_mlp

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
    if _STEP_OBSERVER is not None:  # the horizon is one launch: the observer sees every step first
        for t in range(horizon):
            _STEP_OBSERVER(t)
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
    return _masked(x, u, q, qd, fail.long())


def linear_gaussian_offset(k: torch.Tensor, chol: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    """The open-loop part of a noisy linear-Gaussian action, k_t + chol(C_t) n_t: [B, T, dU]."""
    return k + (chol @ noise.unsqueeze(-1)).squeeze(-1)


def linear_gaussian_action(K: torch.Tensor, k: torch.Tensor, chol: torch.Tensor, noise: torch.Tensor) -> ActionFn:
    """u_t = K_t x_t + k_t + chol(C_t) n_t. K [B, T, dU, dX], k [B, T, dU], chol [B, T, dU, dU], noise [B, T, dU]."""
    B, T, dU, dX = K.shape if K.dim() == 4 else (None,) * 4
    if K.dim() != 4 or tuple(k.shape) != (B, T, dU) or tuple(chol.shape) != (B, T, dU, dU) \
            or tuple(noise.shape) != (B, T, dU):
        raise ValueError(f"K, k, chol, noise: expected [B, T, dU, dX], [B, T, dU], [B, T, dU, dU], [B, T, dU]; "
                         f"got {list(K.shape)}, {list(k.shape)}, {list(chol.shape)}, {list(noise.shape)}")
    offset = linear_gaussian_offset(k, chol, noise)  # all time steps at once


    def act(t: int, x: torch.Tensor) -> torch.Tensor:
        return (K[:, t] @ x.unsqueeze(-1)).squeeze(-1) + offset[:, t]

    return act
