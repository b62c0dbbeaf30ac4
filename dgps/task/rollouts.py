"""How the arm is simulated: the step-by-step reference rollouts and the loop's `RolloutEngine`s
(docs/design.md, "Reference and acceleration").

All B trajectories advance together and come back as `dgps.task.rollout_result.Rollouts`
(a trajectory that goes non-finite is frozen, flagged and excluded downstream).

- `rollout`: any `step`/`state` pair, one control step at a time, the readable reference;
- `simulate`: `rollout` through the simulator's closed loop (one Warp launch per step, any
  features, any controller), which tests/test_rollouts.py checks against `rollout`;
- the engines behind `accel.rollouts` (built by `dgps.run.accel`): every engine runs B rollouts
  of the reaching task from joint states q0, qd0 [B, n], rollout b in condition ids[b] (its
  target and obstacle), with three kinds of controller:
  `linear_gaussian` (u_t = K_t x_t + offset_t, the local controllers, step 3), `controlled`
  (u_t = action(t, x_t), any torch controller: the noisy global policy) and `network`
  (u_t = policy(x_t), the global policy without noise, step 10).

`StepRollouts` (accel=none) is the reference: `rollout`, one `sim.step` per control step with the
task's torch features (`ReachingTask.state`) and the controller in torch; the physics step itself
is the simulator's Warp kernel, which has no torch twin. `KernelRollouts` (accel=cpu, gpu) runs
the features and the controller inside Warp (dgps.task.rollout_kernels: `simulate_linear_gaussian`,
`simulate_mlp`, one launch for the horizon; `simulate_features`, the torch controller between
per-step launches). tests/test_accel.py (test_rollout_engines_agree) checks the two against each
other.
"""
from __future__ import annotations

import logging
from typing import Callable, Protocol

import torch

from dgps.task.rollout_kernels import MAX_LAYERS, simulate_features, simulate_linear_gaussian, simulate_mlp
from dgps.task.rollout_result import Rollouts, masked

__all__ = ["rollout", "simulate", "RolloutEngine", "StepRollouts", "KernelRollouts", "rollout_engine"]

log = logging.getLogger(__name__)

StepFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
StateFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
ActionFn = Callable[[int, torch.Tensor], torch.Tensor]
FeatureFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


# ----------------------------------------------------------------------------------------------
# the references
# ----------------------------------------------------------------------------------------------
def rollout(step: StepFn, state: StateFn, q0: torch.Tensor, qd0: torch.Tensor, horizon: int,
            action: ActionFn) -> Rollouts:
    """Run `horizon` control steps. q0, qd0 [B, n]; action(t, x [B, dX]) -> u [B, dU].

    The step-by-step reference for any `step`/`state` pair; the loop itself runs `simulate`
    (the simulator's closed loop), which tests/test_rollouts.py checks against this."""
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


def simulate(sim, features: FeatureFn, q0: torch.Tensor, qd0: torch.Tensor, horizon: int,
             action: ActionFn) -> Rollouts:
    """`rollout` through the simulator's closed loop (`physics.ArmDynamics.closed_loop`): one
    Warp launch per step, which also computes the next EE pose, and no host synchronization
    inside the loop. Finite trajectories equal `rollout`'s with `sim.step` (tests/test_rollouts.py);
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
        x = features(q, qd, pose)
        u = action(t, x)
        xs.append(x)
        us.append(u)
        return u

    out = sim.closed_loop(q0, qd0, horizon, controller)
    return masked(torch.stack(xs, 1), torch.stack(us, 1), out["q"], out["qd"], out["fail_step"])


# ----------------------------------------------------------------------------------------------
# the loop's engines
# ----------------------------------------------------------------------------------------------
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
    """The reference: `rollout` with `sim.step` and `ReachingTask.state`."""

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
