"""What the loop needs of its three exchangeable parts: the dynamics model, the task and the simulator.

Structural types (`typing.Protocol`): any class with these members fits, no inheritance needed.
`dgps.algo.components.Components` is typed with them; tests/test_interfaces.py checks that the project's
classes satisfy them (`runtime_checkable` isinstance, which checks that the members exist).

- `DynamicsModel`: `dgps.dynamics.fitted.FittedDynamics`, `dgps.dynamics.joint_lift.JointSpaceFittedDynamics`,
  `dgps.dynamics.analytic.AnalyticDynamics`, `dgps.dynamics.numdiff.NumDiffDynamics`; chosen by
  `dynamics.kind` in `dgps.algo.components.build`.
- `Task`: `dgps.task.reaching.ReachingTask` (conditions, the state map x = phi(q, qd) and its Jacobian, the cost).
- `Simulator`: `physics.ArmDynamics` (batched steps, closed-loop rollouts, step Jacobians, the
  end-effector pose). `WarpSimulator` adds the hooks through which `dgps.task.rollout_kernels` fuses
  the controller into the simulator's own Warp kernels.
"""
from __future__ import annotations

from typing import Any, Callable, Optional, Protocol, runtime_checkable

import torch

from dgps.lqg import LinearGaussianDynamics
from dgps.task.sampling import SampleBatch

__all__ = ["DynamicsModel", "Task", "Simulator", "WarpSimulator", "protocol_members", "missing_members"]


@runtime_checkable
class DynamicsModel(Protocol):
    """Linear-Gaussian dynamics of the task state from a condition's samples (Algorithm 1, step 4)."""

    info: dict  # diagnostics of the last update (`n_valid` [M], ...), read into metrics.csv

    def update(self, samples: SampleBatch) -> LinearGaussianDynamics:
        """samples [M, N, T, ...] -> dynamics [M, T, ...] (F, f, W, mu0, Sigma0)."""
        ...

    def state_dict(self) -> dict:
        """What a checkpoint must hold to continue bitwise (a prior's buffers; {} when stateless)."""
        ...

    def load_state_dict(self, state: dict) -> None:
        ...


@runtime_checkable
class Task(Protocol):
    """The conditions (train then test), the state map and its Jacobian, and the cost."""

    conditions: tuple  # dgps.task.reaching.Condition: q0 [n], target and obstacle poses [4, 4]
    planar: bool
    obstacle_radius: float
    obstacle_height: float
    cost: Any  # dgps.task.cost.ReachingCost: evaluate / expand

    @property
    def n_train(self) -> int: ...

    @property
    def dX(self) -> int: ...

    @property
    def dU(self) -> int: ...

    @property
    def layout(self) -> Any: ...  # dgps.task.cost.StateLayout

    def state(self, q: torch.Tensor, qd: torch.Tensor, condition: Any = None, **frames: Any) -> torch.Tensor:
        """q, qd [..., n] -> x [..., dX]."""
        ...

    def state_jacobian(self, q: torch.Tensor, qd: torch.Tensor, condition: Any = None,
                       **frames: Any) -> torch.Tensor:
        """d x / d [q; qd]: [..., dX, 2n]."""
        ...

    def initial_state(self, condition: int) -> torch.Tensor: ...

    def condition_frames(self, condition: Any, dtype: torch.dtype = torch.float64,
                         device: Any = None) -> Any: ...

    def feature_frames(self, target: torch.Tensor, obstacle: torch.Tensor) -> dict: ...

    def pose_state_fn(self, target: torch.Tensor, obstacle: torch.Tensor) -> Callable: ...

    def with_fk(self, fn: Any, device: Any) -> "Task":
        """The same task with the simulator's forward kinematics for its pose features."""
        ...


@runtime_checkable
class Simulator(Protocol):
    """A batched simulator of the arm, one control step = `substeps` integrator steps of `h`."""

    n: int  # joints
    h: float  # integrator step (s)
    substeps: int
    device: Any
    dtype: torch.dtype

    def step(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, return_status: bool = False):
        """q, qd, tau [B, n] -> (q', qd') [B, n] (and the [B] non-finite flags)."""
        ...

    def linearize(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, return_step: bool = False,
                  method: str = "forward"):
        """-> A [B, 2n, 2n], B [B, 2n, n] (and q', qd'): the Jacobians of `step`."""
        ...

    def closed_loop(self, q0: torch.Tensor, qd0: torch.Tensor, horizon: int, *args: Any, **kwargs: Any):
        ...

    def ee_pose(self, q: torch.Tensor) -> torch.Tensor:
        """q [B, n] -> end-effector pose [B, 4, 4]."""
        ...

    def bias(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor: ...


@runtime_checkable
class WarpSimulator(Simulator, Protocol):
    """A `Simulator` whose step is a Warp function `dgps.task.rollout_kernels` can call from its kernels."""

    @property
    def kernels(self) -> Any: ...

    @property
    def warp_model(self) -> Any: ...

    @property
    def warp_device(self) -> Any: ...

    @property
    def warp_scalar(self) -> Any: ...

    def stream(self) -> Any: ...

    def check_state(self, name: str, x: Any, batch: Optional[int] = None) -> torch.Tensor: ...


def protocol_members(protocol: type) -> list[str]:
    """The public member names a protocol declares (methods, properties, annotated attributes)."""
    names: set[str] = set()
    for cls in protocol.__mro__:
        if cls in (Protocol, object) or not getattr(cls, "_is_protocol", False):
            continue
        names.update(n for n in (*vars(cls), *getattr(cls, "__annotations__", {})) if not n.startswith("_"))
    return sorted(names)


def missing_members(obj: Any, protocol: type) -> list[str]:
    """The protocol members `obj` lacks (why `isinstance(obj, protocol)` is False)."""
    return [n for n in protocol_members(protocol) if not hasattr(obj, n)]
