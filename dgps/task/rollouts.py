"""The loop's rollouts behind one interface: `RolloutEngine`, a step-by-step torch reference
and the whole-horizon Warp kernels beside it (docs/design.md, "Reference and acceleration").

Every engine runs B rollouts of the reaching task from joint states q0, qd0 [B, n], rollout b
in condition ids[b] (its target and obstacle), and returns `dgps.task.sampling.Rollouts`:

- `linear_gaussian`: u_t = K_t x_t + offset_t (the local controllers, step 3),
- `controlled`: u_t = action(t, x_t), any torch controller (the noisy global policy),
- `network`: u_t = policy(x_t), the global policy without noise (step 10).

`StepRollouts` (accel=none) is the reference: `dgps.task.sampling.rollout`, one `sim.step` per
control step with the task's torch features (`ReachingTask.state`) and the controller in
torch; the physics step itself is the simulator's Warp kernel, which has no torch twin.
`KernelRollouts` (accel=cpu, gpu) runs the features and the controller inside Warp
(`simulate_linear_gaussian`, `simulate_mlp`: one launch for the horizon; `simulate_features`:
the torch controller between per-step launches). tests/test_accel.py (test_rollout_engines_agree) checks the two
against each other.
"""
from __future__ import annotations

from typing import Callable, Protocol

import torch

from dgps.task.sampling import Rollouts, rollout, simulate_features, simulate_linear_gaussian, simulate_mlp

__all__ = ["RolloutEngine", "StepRollouts", "KernelRollouts", "rollout_engine"]

ActionFn = Callable[[int, torch.Tensor], torch.Tensor]


class RolloutEngine(Protocol):
    """B rollouts of `task` (a `dgps.task.reaching.ReachingTask`) through `sim` (`physics.ArmDynamics`);
    ids long [B]: each rollout's condition; q0, qd0 [B, n] float64 on the sim's device."""

    name: str

    def linear_gaussian(self, sim, task, ids: torch.Tensor, q0: torch.Tensor, qd0: torch.Tensor,
                        K: torch.Tensor, offset: torch.Tensor) -> Rollouts:
        """u_t = K_t x_t + offset_t; K [B, T, n, dX], offset [B, T, n]."""
        ...

    def controlled(self, sim, task, ids: torch.Tensor, q0: torch.Tensor, qd0: torch.Tensor,
                   horizon: int, action: ActionFn) -> Rollouts:
        """u_t = action(t, x_t [B, dX]) -> [B, n] float64."""
        ...

    def network(self, sim, task, ids: torch.Tensor, q0: torch.Tensor, qd0: torch.Tensor,
                horizon: int, policy) -> Rollouts:
        """u_t = policy(x_t) (a `dgps.policy.network.GlobalPolicy`), widened to float64."""
        ...


class StepRollouts:
    """The reference: `dgps.task.sampling.rollout` with `sim.step` and `ReachingTask.state`."""

    name = "steps"

    @staticmethod
    def _state(sim, task, ids):
        target, obstacle = task.condition_frames(ids, torch.float64, sim.device)
        return lambda q, qd: task.state(q, qd, target=target, obstacle=obstacle)

    def linear_gaussian(self, sim, task, ids, q0, qd0, K, offset) -> Rollouts:
        K, offset = K.to(q0), offset.to(q0)

        def act(t, x):
            return (K[:, t] @ x.unsqueeze(-1)).squeeze(-1) + offset[:, t]

        return rollout(sim.step, self._state(sim, task, ids), q0, qd0, K.shape[1], act)

    def controlled(self, sim, task, ids, q0, qd0, horizon, action) -> Rollouts:
        return rollout(sim.step, self._state(sim, task, ids), q0, qd0, horizon, action)

    def network(self, sim, task, ids, q0, qd0, horizon, policy) -> Rollouts:
        return self.controlled(sim, task, ids, q0, qd0, horizon, lambda t, x: policy(x).to(torch.float64))


class KernelRollouts:
    """The Warp rollout kernels of `dgps.task.rollout_kernels`, with the task's features inside."""

    name = "kernels"

    @staticmethod
    def _frames(sim, task, ids) -> dict:
        return task.feature_frames(*task.condition_frames(ids, torch.float64, sim.device))

    def linear_gaussian(self, sim, task, ids, q0, qd0, K, offset) -> Rollouts:
        # the whole horizon in one Warp launch: controller and features inside
        return simulate_linear_gaussian(sim, self._frames(sim, task, ids), q0, qd0, K, offset)

    def controlled(self, sim, task, ids, q0, qd0, horizon, action) -> Rollouts:
        return simulate_features(sim, self._frames(sim, task, ids), q0, qd0, horizon, action)

    def network(self, sim, task, ids, q0, qd0, horizon, policy) -> Rollouts:
        from dgps.task.rollout_kernels import MAX_LAYERS

        frames = self._frames(sim, task, ids)
        layers = policy.relu_mlp_layers() if hasattr(policy, "relu_mlp_layers") else None
        if layers is not None and len(layers) <= MAX_LAYERS:  # the network inside the kernel: one launch
            return simulate_mlp(sim, frames, q0, qd0, horizon, layers, policy.x_mean, policy.x_std)
        net = policy.rollout_fn()  # the forward pass without nn.Module's per-call layers
        return simulate_features(sim, frames, q0, qd0, horizon, lambda t, x: net(x).to(torch.float64))


ENGINES = {"steps": StepRollouts, "kernels": KernelRollouts}


def rollout_engine(name: str) -> RolloutEngine:
    """The engine of `accel.rollouts`: "steps" (the reference) or "kernels"."""
    if name not in ENGINES:
        raise ValueError(f"rollouts: expected one of {', '.join(ENGINES)}, got {name!r}")
    return ENGINES[name]()
