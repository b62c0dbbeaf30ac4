"""What one run of Algorithm 1 is built from: `Components`, made once from the config by `build`
(the robot, the reaching task, the simulator, the dynamics model of dynamics.kind, the global
policy, the accelerated pieces of cfg.accel)."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from dgps.algo.execution import pipelined, supervised_worker
from dgps.algo.interfaces import DynamicsModel, Task, WarpSimulator
from dgps.config import Config
from dgps.dynamics.analytic import AnalyticDynamics
from dgps.dynamics.fitted import FittedDynamics, fitted_config
from dgps.dynamics.joint_lift import JointSpaceFittedDynamics
from dgps.dynamics.numdiff import NumDiffDynamics
from dgps.policy.network import GlobalPolicy
from dgps.run.accel import accel_for
from dgps.task.reaching import ReachingTask

__all__ = ["Components", "build"]


@dataclass
class Components:
    """Everything built once per run from the config (immutable models; learners keep state)."""

    cfg: Config
    robot: object  # robots.Robot
    task: Task  # dgps.task.reaching.ReachingTask
    sim: WarpSimulator  # physics.ArmDynamics
    dynamics_model: DynamicsModel  # by dynamics.kind: (JointSpace)FittedDynamics, AnalyticDynamics, NumDiffDynamics
    policy: torch.nn.Module  # the global policy pi_theta
    device: torch.device
    train_ids: torch.Tensor  # [M] condition indices of the training conditions
    test_ids: torch.Tensor  # [M_test]
    accel: object  # dgps.run.accel.Accel: the implementation of each accelerated piece (cfg.accel)


def build(cfg: Config) -> Components:
    from physics import ArmDynamics
    from robots import load_robot

    torch.set_num_threads(cfg.threads)
    device = torch.device(cfg.device)
    accel = accel_for(cfg.accel)
    robot = load_robot(cfg.task.robot)
    task = ReachingTask.from_config(cfg.task, robot)
    sim = ArmDynamics(robot, cfg.task.dt, cfg.task.substeps, device=str(device), dtype=torch.float64)
    if accel.warp_fk:  # else pytorch-kinematics, the reference's (accel=none)
        task = task.with_fk(sim.ee_pose, sim.device)
    M, n = task.n_train, robot.n_joints
    train_ids = torch.arange(M)
    test_ids = torch.arange(M, len(task.conditions))
    d = cfg.dynamics
    if d.kind == "fitted":
        model = FittedDynamics(fitted_config(d, seed=cfg.seed))
        if d.fit_state == "joint":  # the task rows from the kinematics (dgps.dynamics.joint_lift)
            model = JointSpaceFittedDynamics(model, lambda q, qd, c: task.state_jacobian(q, qd, c), n,
                                             train_ids, task_floor=d.cov_floor)
    elif d.kind == "numdiff":
        model = NumDiffDynamics(sim, lambda q, qd, c: task.state_jacobian(q, qd, c), n, train_ids,
                                cov_floor=d.cov_floor, task_rows=d.analytic_task_rows, eps=d.numdiff_eps)
    else:
        model = AnalyticDynamics(sim, lambda q, qd, c: task.state_jacobian(q, qd, c), n, train_ids,
                                 cov_floor=d.cov_floor, task_rows=d.analytic_task_rows)
    if pipelined(cfg, device) and cfg.iterations > 1 and cfg.supervised_worker and accel.supervised.uses_worker:
        supervised_worker(cfg.threads)  # the child imports torch while iteration 0 runs
    torch.manual_seed(cfg.seed)
    policy = GlobalPolicy(task.dX, task.dU, hidden=tuple(cfg.task.policy.hidden)).to(device)
    return Components(cfg, robot, task, sim, model, policy, device, train_ids, test_ids, accel)
