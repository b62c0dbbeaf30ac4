"""`Rollouts`, what every rollout of the arm returns (the reference loops of dgps.task.rollouts and
the Warp kernels' launch wrappers of dgps.task.rollout_kernels alike), and `masked`, which
freezes a trajectory from its first non-finite step on.

A trajectory whose state becomes non-finite is frozen (its later rows are held at zero so the rest
of the batch is unaffected), flagged in `finite`, and excluded downstream.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

__all__ = ["Rollouts", "masked"]

log = logging.getLogger(__name__)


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


def masked(x, u, q, qd, kernel_fail) -> Rollouts:
    """Rollouts with each trajectory's rows zeroed from its first non-finite step on: the
    kernel's (torque or new state; kernel_fail [B] long, -1 for none) or the first non-finite
    x or u. x [B, T, dX], u [B, T, dU], q/qd [B, T+1, n]."""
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
