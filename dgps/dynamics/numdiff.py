"""Linear-Gaussian dynamics from central finite differences of the simulator (`dynamics=numdiff`).

`AnalyticDynamics` with one thing swapped: A_t = d s' / d s and B_t = d s' / d u come from central
differences of `ArmDynamics.step` (`dgps.dynamics.central_differences.step_jacobians`, step `eps`, every perturbation
of every sample state in one batched step) instead of the forward-mode tangents. The averaging
into F_t, f_t, W_t, the task-state chain rule, `task_rows` and the initial state distribution are
AnalyticDynamics's code. The simulator must run in float64: in float32 the round-off of a
difference quotient at eps = 1e-6 is about 1e-1 relative.

What it is for: a reference that needs no derivative code (the Crocoddyl NumDiff idea), to check
the analytic model on the loop's own samples (`python -m dgps.tools.compare_linearization`), and a
dynamics model for simulators without Jacobians. Away from the torque clip and the joint stops
it equals `dynamics=analytic` to about 1e-8 relative; across a kink the stencil averages the two
one-sided slopes where the exact Jacobian takes one side.
"""
from __future__ import annotations

import torch

from dgps.dynamics.analytic import AnalyticDynamics, StateJacobianFn
from dgps.dynamics.central_differences import DEFAULT_EPS, step_jacobians


class NumDiffDynamics(AnalyticDynamics):
    """`update(samples) -> LinearGaussianDynamics` [M, T, ...] from central differences of `sim.step`.

    Arguments as `AnalyticDynamics`, plus eps: the finite-difference step (in the units of q, qd
    and tau; > 0).
    """

    def __init__(self, sim, state_jacobian: StateJacobianFn, n_joints: int, condition_ids: torch.Tensor,
                 cov_floor: float = 1e-6, task_rows: str = "full", eps: float = DEFAULT_EPS):
        if not eps > 0:
            raise ValueError(f"eps: must be > 0, got {eps}")
        if sim.dtype != torch.float64:
            raise ValueError(f"NumDiffDynamics needs a float64 simulator, got {sim.dtype}")
        self.eps = float(eps)
        super().__init__(sim, state_jacobian, n_joints, condition_ids, cov_floor=cov_floor, task_rows=task_rows,
                         linearize=self._numdiff_linearize)

    def _numdiff_linearize(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor):
        A, B = step_jacobians(self.sim.step, q, qd, tau, self.eps)
        qn, qdn = self.sim.step(q, qd, tau)
        return A, B, qn, qdn
