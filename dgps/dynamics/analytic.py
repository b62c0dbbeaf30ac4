"""Linear-Gaussian dynamics from the simulator's exact Jacobians (`dynamics=analytic`, our addition).

The task state is x = phi(s) with s = [q; qd] its first 2n entries (the rest, the end-effector pose
relative to target and obstacle, are functions of q). One control step is s' = step(s, u), so

    d x_{t+1} / d x_t = J_phi(s_{t+1}) [A_t, 0],     d x_{t+1} / d u_t = J_phi(s_{t+1}) B_t,

with A_t, B_t the exact Jacobians of the whole step (`ArmDynamics.linearize`, forward-mode
tangents through the substeps) and J_phi = d phi / d s. F_t is the average of
these per-sample Jacobians over the N samples of a condition, f_t = mean(x_{t+1}) - F_t mean(z_t)
(so the model passes through the sample means) and W_t the covariance of the one-step residuals
plus a floor. The initial state distribution is the sample mean and covariance of x_0 plus the
floor. Output type and shapes equal those of `FittedDynamics.update`.

task_rows="delta" writes the task-space rows as increments instead,
x_task' = x_task + phi(step(s, u)) - phi(s), linearized as [J(s') A - J(s), I] and J(s') B. On the
samples (where x_task = phi(s)) both are first-order exact; the delta form keeps the strong
correlation of x_task' with x_task across the sample spread, which the "full" form (zero columns
for x_task) discards. See `python -m dgps.tools.compare_linearization dynamics.analytic_task_rows=delta`.
"""
from __future__ import annotations

from typing import Callable, Optional

import torch

from dgps.lqg import LinearGaussianDynamics
from dgps.task.sampling import SampleBatch

# (q [B, n], qd [B, n], condition index [B]) -> d phi / d s [B, dX, 2n]
StateJacobianFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
# (q, qd, tau [B, n]) -> (A [B, 2n, 2n], B [B, 2n, n], q' [B, n], qd' [B, n]): the step's Jacobians and the step
StepLinearizeFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor],
                           tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]]


class AnalyticDynamics:
    """`update(samples) -> LinearGaussianDynamics` [M, T, ...] by linearizing the simulator.

    sim: a `physics.ArmDynamics` (its `linearize(q, qd, tau, method="forward") -> (A [B,2n,2n],
    B [B,2n,n])`);
    state_jacobian: the Jacobian of the task's state map; condition_ids [M] maps the sample
    batch's rows to the task's condition indices; cov_floor: added to W_t and to the x_0 covariance.
    linearize: where A_t, B_t come from (a `StepLinearizeFn`, in the simulator's dtype); None: the
    simulator's exact forward-mode Jacobians. `dgps.dynamics.numdiff.NumDiffDynamics` passes central
    differences of `sim.step` and is otherwise this model.
    """

    def __init__(self, sim, state_jacobian: StateJacobianFn, n_joints: int, condition_ids: torch.Tensor,
                 cov_floor: float = 1e-6, task_rows: str = "full", linearize: Optional[StepLinearizeFn] = None):
        if cov_floor <= 0:
            raise ValueError(f"cov_floor: must be > 0, got {cov_floor}")
        if task_rows not in ("full", "delta"):
            raise ValueError(f"task_rows: expected 'full' or 'delta', got {task_rows!r}")
        self.task_rows = task_rows
        self.sim = sim
        self.state_jacobian = state_jacobian
        self.n = int(n_joints)
        self.condition_ids = torch.as_tensor(condition_ids, dtype=torch.long)
        self.cov_floor = float(cov_floor)
        self.linearize: StepLinearizeFn = linearize or self._exact_linearize
        self.info: dict = {}

    def _exact_linearize(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor):
        return self.sim.linearize(q, qd, tau, return_step=True, method="forward")

    def jacobians(self, samples: SampleBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-sample full-state Jacobians: Fx [M, N, T-1, dX, dX], Fu [M, N, T-1, dX, dU]."""
        M, N, T, dX = samples.x.shape
        n, dU = self.n, samples.dU
        x = samples.x.to(torch.float64)
        u = samples.u.to(torch.float64)
        s = x[..., : 2 * n]
        q, qd = s[:, :, :-1, :n].reshape(-1, n), s[:, :, :-1, n:].reshape(-1, n)
        sim_dtype = self.sim.dtype
        A, B, qn, qdn = self.linearize(q.to(sim_dtype), qd.to(sim_dtype), u[:, :, :-1].reshape(-1, dU).to(sim_dtype))
        A, B = A.to(torch.float64), B.to(torch.float64)
        cond = self.condition_ids.to(x.device).view(M, 1, 1).expand(M, N, T - 1).reshape(-1)
        # J_phi at the simulated successor of each sample state (equal to the sample's next state
        # for real rollouts; exact for any batch)
        J = self.state_jacobian(qn.to(torch.float64), qdn.to(torch.float64), cond).to(torch.float64)  # [P, dX, 2n]
        Fx = torch.zeros(J.shape[0], dX, dX, dtype=torch.float64, device=x.device)
        Fx[:, :, : 2 * n] = J @ A
        if self.task_rows == "delta":
            J0 = self.state_jacobian(q, qd, cond).to(torch.float64)
            Fx[:, 2 * n:, : 2 * n] -= J0[:, 2 * n:]
            Fx[:, 2 * n:, 2 * n:] = torch.eye(dX - 2 * n, dtype=torch.float64, device=x.device)
        Fu = J @ B
        return Fx.view(M, N, T - 1, dX, dX), Fu.view(M, N, T - 1, dX, dU)

    def update(self, samples: SampleBatch) -> LinearGaussianDynamics:
        M, N, T, dX = samples.x.shape
        ok = samples.usable()  # [M, N]
        w = ok.to(torch.float64)
        cnt = w.sum(1).clamp_min(1.0)  # [M]
        Fx, Fu = self.jacobians(samples)
        wj = w.view(M, N, 1, 1, 1)
        F = torch.cat([(Fx * wj).sum(1), (Fu * wj).sum(1)], -1) / cnt.view(M, 1, 1, 1)  # [M, T-1, dX, dZ]
        x = samples.x.to(torch.float64)
        z = torch.cat([x, samples.u.to(torch.float64)], -1)[:, :, :-1]  # [M, N, T-1, dZ]
        xn = x[:, :, 1:]
        wv = w.view(M, N, 1, 1)
        zbar = (z * wv).sum(1) / cnt.view(M, 1, 1)
        xnbar = (xn * wv).sum(1) / cnt.view(M, 1, 1)
        f = xnbar - (F @ zbar.unsqueeze(-1)).squeeze(-1)
        resid = xn - ((F.unsqueeze(1) @ z.unsqueeze(-1)).squeeze(-1) + f.unsqueeze(1))  # [M, N, T-1, dX]
        resid = resid * wv
        eye = torch.eye(dX, dtype=torch.float64, device=x.device)
        W = (resid.unsqueeze(-1) @ resid.unsqueeze(-2)).sum(1) / cnt.view(M, 1, 1, 1) + self.cov_floor * eye
        # the last step has no successor: repeat T-2 for shape regularity (unused by the forward pass)
        F = torch.cat([F, F[:, -1:]], 1)
        f = torch.cat([f, f[:, -1:]], 1)
        W = torch.cat([W, W[:, -1:]], 1)
        x0 = x[:, :, 0]
        mu0 = (x0 * w.view(M, N, 1)).sum(1) / cnt.view(M, 1)
        d0 = (x0 - mu0.unsqueeze(1)) * w.view(M, N, 1)
        S0 = d0.mT @ d0 / cnt.view(M, 1, 1) + self.cov_floor * eye
        self.info = {"n_valid": ok.sum(1)}
        return LinearGaussianDynamics(F, f, 0.5 * (W + W.mT), mu0, 0.5 * (S0 + S0.mT))

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        pass
