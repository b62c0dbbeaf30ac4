"""The `accel` switch: which implementation of each accelerated piece a run uses.

Every accelerated piece has a readable torch reference and the fast version beside it, behind
one small interface each (docs/design.md, "Reference and acceleration"):

    piece               interface                          reference (accel=none)        accelerated (accel=cpu, gpu)
    dual solver sweep   dgps.lqg.sweep.SweepBackend        TorchSweep ("torch")          dgps.lqg.fused.WarpSweep ("warp"),
                                                                                       WarpTilesSweep ("warp_tiles")
    expected cost       dgps.lqg.backends.ExpectedCost     laplace_expected_cost          warp_expected_cost
    rollouts + features dgps.task.rollouts.RolloutEngine        StepRollouts ("steps")        KernelRollouts ("kernels")
    supervised step     dgps.policy.network.SupervisedTrainer      PlainAdamTrainer ("plain")    PackedAdamTrainer ("packed"),
                                                                                       GraphedAdamTrainer ("graphed", CUDA)

conf/accel/{none,cpu,gpu}.yaml set the four choices (AccelConfig in dgps.config; each can also
be set alone, e.g. accel.sweep=torch). accel=cpu is the default and today's numbers; accel=none
runs every piece on its torch reference (the end-effector kinematics too: pytorch-kinematics
instead of the simulator's Warp FK), except the simulator's own physics (its step, the gravity
torque of the initial controller, the analytic dynamics' linearization), which has no torch
twin; accel=gpu is accel=cpu's choices on device=cuda.
"""
from __future__ import annotations

from dataclasses import dataclass

from dgps.config import AccelConfig

__all__ = ["Accel", "accel_for"]


@dataclass(frozen=True)
class Accel:
    """The implementations one run uses (built once by `dgps.algo.components.build`)."""

    name: str
    sweep: str  # dualist_update's backend: "torch" | "warp" | "warp_tiles"
    expected_cost: str  # dgps.lqg.backends.laplace_costs' backend: "torch" | "warp"
    rollouts: object  # a dgps.task.rollouts.RolloutEngine
    supervised: object  # a dgps.policy.network.SupervisedTrainer

    @property
    def warp_fk(self) -> bool:
        """Whether the task's EE kinematics are the simulator's Warp FK (the kernel rollouts'
        companion) rather than pytorch-kinematics (the reference's)."""
        return self.rollouts.name == "kernels"


def accel_for(a: AccelConfig) -> Accel:
    from dgps.policy.network import supervised_trainer
    from dgps.task.rollouts import rollout_engine

    return Accel(a.name, a.sweep, a.expected_cost, rollout_engine(a.rollouts), supervised_trainer(a.supervised))
