"""Fitted dynamics of the joint state, lifted to the task state by the kinematics
(`dynamics.fit_state=joint`, the default; the paper's whole-state regression: `full`,
preset=paper). RESULTS.md ("Learning") has what it changes.

The task state is x = phi(s) = [s; h(q)] with s = [q; qd] (2n entries) and h the end-effector pose
relative to the target and to the obstacle (`ReachingTask.state`). Regressing x_{t+1} on all of
[x_t; u_t] (`fit_state=full`) asks the sample fit for coefficients along directions in which the
samples never vary: every sample of a condition has g_pos - o_pos = obstacle - target exactly, and h
is a function of q, so the spread of x_t has rank 2n at most. The fit's coefficients along those
directions come from the prior alone; the LQG then puts large, opposite gains on g and o (they
cancel on the samples) and the forward pass grows the floor's variance along them without bound.

Here the mixture prior and the NIW posterior see only s (`FittedDynamics` on [s_t; u_t; s_{t+1}],
D = 4n + dU instead of 2 dX + dU) and the task rows follow from the kinematics, linearized at the
samples' mean next state sbar_{t+1} (J = d phi / d s there, `ReachingTask.state_jacobian`):

    x_{t+1} = xbar_{t+1} + J (s_{t+1} - sbar_{t+1}),   s_{t+1} ~ N(F_s [s_t; u_t] + f_s, W_s)
    =>  F = J [F_s^x, 0, F_s^u]   (zero columns for the task features h(q_t))
        f = xbar_{t+1} + J (f_s - sbar_{t+1}),   W = J W_s J' + floor on the task block.

The joint rows of (F, f, W) are the joint fit's own (J's joint rows are the identity). The same
structure as `dynamics=analytic`'s "full" task rows, with A_t, B_t fitted instead of differentiated.
Shapes: M conditions, N samples, T steps, n joints, dX = 2n + task features, dU.
"""
from __future__ import annotations

from typing import Any, Callable

import torch

from dgps.dynamics.fitted import FittedDynamics, fit_initial_state
from dgps.lqg import LinearGaussianDynamics
from dgps.task.sampling import SampleBatch

__all__ = ["JointSpaceFittedDynamics"]

# (q [B, n], qd [B, n], condition index [B]) -> d phi / d s [B, dX, 2n]
StateJacobianFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


class JointSpaceFittedDynamics:
    """`update(samples) -> LinearGaussianDynamics` [M, T, dX, ...] from a fit of [q; qd] alone.

    inner: the `FittedDynamics` that fits the joint state (its buffer and mixture hold 2n-state
    tuples); state_jacobian: d phi / d s of the task's state map; n_joints; condition_ids [M]: the
    task's condition index of each row of the sample batch; task_floor: variance added to the task
    block of W (the lifted J W_s J' has rank 2n).
    """

    def __init__(self, inner: FittedDynamics, state_jacobian: StateJacobianFn, n_joints: int,
                 condition_ids: torch.Tensor, task_floor: float = 1e-6):
        if not task_floor > 0:
            raise ValueError(f"task_floor: must be > 0, got {task_floor}")
        self.inner = inner
        self.state_jacobian = state_jacobian
        self.n = int(n_joints)
        self.condition_ids = torch.as_tensor(condition_ids, dtype=torch.long)
        self.task_floor = float(task_floor)

    @property
    def info(self) -> dict[str, Any]:
        return self.inner.info

    def update(self, samples: SampleBatch) -> LinearGaussianDynamics:
        M, N, T, dX = samples.x.shape
        j = 2 * self.n
        if dX < j:
            raise ValueError(f"samples: dX = {dX} is smaller than the joint state's 2n = {j}")
        joint = SampleBatch(samples.x[..., :j], samples.u, samples.cost, samples.valid)
        dyn_s = self.inner.update(joint)  # F_s [M, T, 2n, 2n + dU]
        dt = dyn_s.F.dtype
        ok = samples.usable()
        w = ok.to(dt)
        x = samples.x.to(dt)
        xbar = torch.einsum("mn,mntd->mtd", w / w.sum(1, keepdim=True).clamp_min(1), x)  # [M, T, dX]
        xnext = torch.cat([xbar[:, 1:], xbar[:, -1:]], 1)  # sbar_{t+1}; step T-1 repeats (unused)
        n = self.n
        cond = self.condition_ids.to(x.device).view(M, 1).expand(M, T).reshape(-1)
        J = self.state_jacobian(xnext[..., :n].reshape(-1, n), xnext[..., n:j].reshape(-1, n), cond)
        J = J.to(dt).reshape(M, T, dX, j)
        Fs = dyn_s.F
        F = x.new_zeros(M, T, dX, dX + samples.dU)
        F[..., :j] = J @ Fs[..., :j]
        F[..., dX:] = J @ Fs[..., j:]
        f = xnext + (J @ (dyn_s.f - xnext[..., :j]).unsqueeze(-1)).squeeze(-1)
        W = J @ dyn_s.cov @ J.mT
        idx = torch.arange(j, dX, device=x.device)
        W[..., idx, idx] += self.task_floor
        W = 0.5 * (W + W.mT)
        x0_mean, x0_cov = fit_initial_state(x[:, :, 0], ok, self.inner.config.x0_var_floor)
        return LinearGaussianDynamics(F, f, W, x0_mean, x0_cov, dtype=dt)

    def state_dict(self) -> dict[str, Any]:
        return self.inner.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.inner.load_state_dict(state)
