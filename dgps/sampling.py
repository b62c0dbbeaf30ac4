"""Batched rollouts of controllers through the simulator (Algorithm 1, step 3, and evaluation).

All M*N trajectories advance together: one simulator call per control step for the whole batch.
A trajectory whose state becomes non-finite is frozen (its later states are held at zero so the
rest of the batch is unaffected), flagged in `finite`, and excluded downstream.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import torch

log = logging.getLogger(__name__)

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
    from dgps.guards import test_hook_step

    for t in range(horizon):
        test_hook_step(t)  # crash-test hook (dgps.guards); no-op unless DGPS_TEST_KILL_AT is set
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
    from dgps.guards import test_hook_step

    if q0.dim() != 2 or tuple(qd0.shape) != tuple(q0.shape):
        raise ValueError(f"q0, qd0: expected two tensors of shape [B, n], got {list(q0.shape)} and {list(qd0.shape)}")
    if horizon < 1:
        raise ValueError(f"horizon: must be >= 1, got {horizon}")
    xs, us = [], []

    def controller(t, q, qd, pose):
        test_hook_step(t)  # crash-test hook (dgps.guards); no-op unless DGPS_TEST_KILL_AT is set
        x = features(q, qd, pose)
        u = action(t, x)
        xs.append(x)
        us.append(u)
        return u

    out = sim.closed_loop(q0, qd0, horizon, controller)
    x, u, q, qd = torch.stack(xs, 1), torch.stack(us, 1), out["q"], out["qd"]
    B, T = x.shape[:2]
    # the kernel sees the torques and the state; a non-finite feature counts too
    steps = torch.arange(T, device=x.device)
    bad_xu = ~(torch.isfinite(x).all(-1) & torch.isfinite(u).all(-1))  # [B, T]
    first_xu = torch.where(bad_xu, steps, T).amin(1)
    fail = torch.where(out["fail_step"] >= 0, out["fail_step"], T).minimum(first_xu)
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


def linear_gaussian_action(K: torch.Tensor, k: torch.Tensor, chol: torch.Tensor, noise: torch.Tensor) -> ActionFn:
    """u_t = K_t x_t + k_t + chol(C_t) n_t. K [B, T, dU, dX], k [B, T, dU], chol [B, T, dU, dU], noise [B, T, dU]."""
    B, T, dU, dX = K.shape if K.dim() == 4 else (None,) * 4
    if K.dim() != 4 or tuple(k.shape) != (B, T, dU) or tuple(chol.shape) != (B, T, dU, dU) \
            or tuple(noise.shape) != (B, T, dU):
        raise ValueError(f"K, k, chol, noise: expected [B, T, dU, dX], [B, T, dU], [B, T, dU, dU], [B, T, dU]; "
                         f"got {list(K.shape)}, {list(k.shape)}, {list(chol.shape)}, {list(noise.shape)}")
    offset = k + (chol @ noise.unsqueeze(-1)).squeeze(-1)  # all time steps at once, [B, T, dU]

    def act(t: int, x: torch.Tensor) -> torch.Tensor:
        return (K[:, t] @ x.unsqueeze(-1)).squeeze(-1) + offset[:, t]

    return act
