"""Drawing samples: `SampleBatch`, a batch of sampled trajectories, the input of every fit in
Algorithm 1 (steps 4-6 and 9), and the rollouts that draw them (step 3, and the evaluation's).

M conditions, N samples per condition, T time steps, dX state, dU action.

- `sample_local`: N noisy rollouts of every local controller p_i (u_t = K_t x_t + k_t + chol(C_t) n_t),
- `sample_policy`: N noisy rollouts of the global policy (algo.sample_from=global),
- `noisy_policy_rollouts`: the same from any conditions (`dgps.eval` too),
- `final_distance`: the end effector's distance to the target after a rollout.

The noise n_t is the seeded, smoothed exploration noise of `dgps.task.noise.exploration_noise`
(scaled by `task.noise_var_scale`: `task_noise`), identical across variants; the rollouts run
through the run's engine (`comp.accel.rollouts`, a `dgps.task.rollouts.RolloutEngine`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

import torch

from dgps.task.noise import exploration_noise
from dgps.task.rollout_result import Rollouts

if TYPE_CHECKING:  # annotations only: the components import every module that imports SampleBatch
    from dgps.algo.components import Components
    from dgps.config import TaskConfig
    from dgps.lqg import LinearGaussianPolicy

__all__ = ["SampleBatch", "sample_local", "sample_linear_gaussian", "sample_policy", "noisy_policy_rollouts", "final_distance",
           "initial_joint_state", "linear_gaussian_offset", "linear_gaussian_action", "task_noise"]

ActionFn = Callable[[int, torch.Tensor], torch.Tensor]


@dataclass(frozen=True, eq=False)
class SampleBatch:
    """Sampled trajectories.

    x [M, N, T, dX] states, u [M, N, T, dU] actions, cost [M, N, T] per-step costs,
    valid [M, N] bool (False for a rollout that went non-finite; such samples are excluded
    from every fit). `valid=None` means all True. Tensors keep their own dtype and device
    (fits convert to float64 themselves).
    """

    x: torch.Tensor
    u: torch.Tensor
    cost: torch.Tensor
    valid: torch.Tensor | None = None

    def __post_init__(self) -> None:
        x, u, cost = (torch.as_tensor(v) for v in (self.x, self.u, self.cost))
        if x.dim() != 4:
            raise ValueError(f"x: expected shape [M, N, T, dX], got {list(x.shape)}")
        M, N, T, _ = x.shape
        if u.dim() != 4 or tuple(u.shape[:3]) != (M, N, T):
            raise ValueError(f"u: expected shape [M, N, T, dU] = [{M}, {N}, {T}, dU], got "
                             f"{list(u.shape)}")
        if tuple(cost.shape) != (M, N, T):
            raise ValueError(f"cost: expected shape [M, N, T] = [{M}, {N}, {T}], got "
                             f"{list(cost.shape)}")
        if N < 1 or T < 1:
            raise ValueError(f"x: need N >= 1 samples and T >= 1 steps, got N = {N}, T = {T}")
        valid = self.valid
        if valid is None:
            valid = torch.ones(M, N, dtype=torch.bool, device=x.device)
        valid = torch.as_tensor(valid, device=x.device)
        if valid.dtype != torch.bool or tuple(valid.shape) != (M, N):
            raise ValueError(f"valid: expected a bool tensor of shape [M, N] = [{M}, {N}], got "
                             f"{valid.dtype} {list(valid.shape)}")
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "u", u.to(x.device))
        object.__setattr__(self, "cost", cost.to(x.device))
        object.__setattr__(self, "valid", valid)

    @property
    def M(self) -> int:
        return self.x.shape[0]

    @property
    def N(self) -> int:
        return self.x.shape[1]

    @property
    def T(self) -> int:
        return self.x.shape[2]

    @property
    def dX(self) -> int:
        return self.x.shape[3]

    @property
    def dU(self) -> int:
        return self.u.shape[3]

    @property
    def device(self) -> torch.device:
        return self.x.device

    def usable(self) -> torch.Tensor:
        """[M, N] bool: `valid` and every state, action and cost finite."""
        fin = (torch.isfinite(self.x).flatten(2).all(-1) & torch.isfinite(self.u).flatten(2).all(-1)
               & torch.isfinite(self.cost).all(-1))
        return self.valid & fin

    def total_cost(self) -> torch.Tensor:
        """[M, N] sum of the per-step costs over the horizon."""
        return self.cost.sum(-1)

    def mean_usable_cost(self) -> torch.Tensor:
        """[M] float64 on the CPU: the mean total cost of each condition's usable samples (NaN where
        none is usable)."""
        total = self.total_cost().to(torch.float64).cpu()
        usable = self.usable().cpu()
        return torch.where(usable, total, torch.full_like(total, float("nan"))).nanmean(1)

    def to(self, device: Any = None, dtype: torch.dtype | None = None) -> "SampleBatch":
        """Copy on another device and/or floating dtype (valid stays bool)."""
        return SampleBatch(self.x.to(device=device, dtype=dtype), self.u.to(device=device, dtype=dtype),
                           self.cost.to(device=device, dtype=dtype), self.valid.to(device=device))

    def select(self, idx: torch.Tensor) -> "SampleBatch":
        """Subset of samples per condition: idx [M, n] long -> SampleBatch with N = n."""
        idx = torch.as_tensor(idx, device=self.device).long()
        if idx.dim() != 2 or idx.shape[0] != self.M:
            raise ValueError(f"idx: expected shape [M, n] = [{self.M}, n], got {list(idx.shape)}")
        if idx.numel() and (idx.min() < 0 or idx.max() >= self.N):
            raise ValueError(f"idx: values must lie in [0, N) = [0, {self.N})")
        M, n = idx.shape

        def take(t: torch.Tensor) -> torch.Tensor:
            j = idx.reshape(M, n, *([1] * (t.dim() - 2))).expand(M, n, *t.shape[2:])
            return torch.gather(t, 1, j)

        return SampleBatch(take(self.x), take(self.u), take(self.cost), take(self.valid))


# ----------------------------------------------------------------------------------------------
# the noisy actions
# ----------------------------------------------------------------------------------------------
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


# ----------------------------------------------------------------------------------------------
# drawing the samples
# ----------------------------------------------------------------------------------------------
def initial_joint_state(comp: Components, ids: torch.Tensor, n_per: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The start states q0, qd0 [C * n_per, n] of conditions ids [C], each repeated n_per times
    (condition-major), at rest."""
    q0 = torch.stack([comp.task.conditions[i].q0 for i in ids.tolist()]).to(comp.device, torch.float64)
    q0 = q0.repeat_interleave(n_per, 0)
    return q0, torch.zeros_like(q0)


def task_noise(task_cfg: TaskConfig, seed: int, stream: int, ids: list[int], n: int, T: int, dU: int) -> torch.Tensor:
    """The exploration noise [len(ids), n, T, dU] (float64, CPU) of the task's settings: smoothed with
    `noise_smooth_sigma`, scaled to `noise_var_scale` (renormalized per trajectory where
    `noise_renormalize`); one function of (seed, stream, condition, sample) for the local
    controllers' samples and the global policy's noisy rollouts alike."""
    return exploration_noise(seed, stream, ids, n, T, dU, task_cfg.noise_smooth_sigma,
                             var_scale=task_cfg.noise_var_scale, renormalize=task_cfg.noise_renormalize)


def sample_local(comp: Components, local: LinearGaussianPolicy, iteration: int) -> tuple[SampleBatch, Rollouts]:
    """N noisy rollouts of every local controller: samples [M, N, T, ...] and the joint states."""
    cfg = comp.cfg
    noise = task_noise(cfg.task, cfg.seed, iteration, comp.train_ids.tolist(), cfg.samples, cfg.horizon, local.dU)
    return sample_linear_gaussian(comp, local, noise, comp.train_ids)


def sample_linear_gaussian(comp: Components, local: LinearGaussianPolicy, noise: torch.Tensor, ids: torch.Tensor
                           ) -> tuple[SampleBatch, Rollouts]:
    """N = noise.shape[1] rollouts of local [M, T, ...] from conditions ids [M] with standard noise
    [M, N, T, dU]: samples [M, N, T, ...] and the joint states. `sample_local` draws a run's noise;
    `dgps.algo.lockstep` joins several runs' controllers, noises and conditions in one call."""
    M, N, T, dU = noise.shape
    rep = lambda t: t.to(comp.device).repeat_interleave(N, 0)  # noqa: E731  [M, ...] -> [M*N, ...]
    offset = linear_gaussian_offset(rep(local.k), rep(local.chol), noise.to(comp.device).reshape(M * N, T, dU))
    q0, qd0 = initial_joint_state(comp, ids, N)
    # cfg.accel.rollouts: one Warp launch for the horizon, or the step-by-step reference (dgps.task.rollouts)
    ro = comp.accel.rollouts.linear_gaussian(comp.sim, comp.task, ids.repeat_interleave(N), q0, qd0,
                                             rep(local.K), offset)
    return _sample_batch(comp, ro, M, N, T, dU), ro


@torch.no_grad()
def noisy_policy_rollouts(comp: Components, ids: torch.Tensor, n: int, seed: int, stream: int) -> Rollouts:
    """n noisy rollouts of the global policy from each condition ids [C] (rows condition-major,
    [C * n]): u_t = mu_theta(x_t) + chol(Sigma_theta) noise_t, noise the smoothed exploration noise
    of (seed, stream, condition, sample) (`dgps.task.noise.exploration_noise`): a condition's noise does
    not depend on the other conditions."""
    cfg, T, dU = comp.cfg, comp.cfg.horizon, comp.task.dU
    noise = task_noise(cfg.task, seed, stream, ids.tolist(), n, T, dU)
    noise = noise.to(comp.device, torch.float64).reshape(len(ids) * n, T, dU)
    noise = noise @ torch.linalg.cholesky(comp.policy.action_cov.to(noise)).mT  # [C*n, T, dU], N m
    net = comp.policy.rollout_fn()
    q0, qd0 = initial_joint_state(comp, ids, n)
    return comp.accel.rollouts.controlled(comp.sim, comp.task, ids.repeat_interleave(n), q0, qd0, T,
                                          lambda t, x: net(x).to(torch.float64) + noise[:, t])


def sample_policy(comp: Components, iteration: int) -> tuple[SampleBatch, Rollouts]:
    """N noisy rollouts of the global policy from every training condition (`algo.sample_from=
    global`, on-policy MDGPS), with the same seeded exploration noise as `sample_local`;
    samples [M, N, T, ...] and the joint states."""
    cfg = comp.cfg
    M, N, T, dU = comp.task.n_train, cfg.samples, cfg.horizon, comp.task.dU
    ro = noisy_policy_rollouts(comp, comp.train_ids, N, cfg.seed, iteration)
    return _sample_batch(comp, ro, M, N, T, dU), ro


def _sample_batch(comp: Components, ro: Rollouts, M: int, N: int, T: int, dU: int) -> SampleBatch:
    """The samples [M, N, T, ...] of rollouts ro [M * N, ...] (condition-major): their per-step
    costs, and valid False where the rollout or its cost went non-finite (that cost zeroed)."""
    x = ro.x.view(M, N, T, -1)
    u = ro.u.view(M, N, T, dU)
    if comp.cfg.task.sample_action == "applied":  # what the arm executed: the simulator clips to the limits
        lim = comp.robot.torque_limit.to(u)
        u = torch.clamp(u, -lim, lim)
    cost = comp.task.cost.evaluate_trajectory(x, u)
    valid = ro.finite.view(M, N) & torch.isfinite(cost).all(-1)
    cost = torch.where(valid[..., None], cost, torch.zeros_like(cost))
    return SampleBatch(x, u, cost, valid)


def final_distance(comp: Components, ro: Rollouts, ids: torch.Tensor) -> torch.Tensor:
    """End-effector position distance to the target [B] after the last step of rollouts `ro`
    of conditions ids [B] (NaN for a rollout that went non-finite)."""
    x_final = comp.task.state(ro.q[:, -1], ro.qd[:, -1], ids.to(comp.device))
    g = x_final[:, comp.task.layout.g_slice]
    npos = 2 if comp.task.planar else 3
    dist = g[:, :npos].norm(dim=-1)
    return torch.where(ro.finite, dist, torch.full_like(dist, float("nan")))
