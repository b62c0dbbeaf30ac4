"""Step 9's two ends, shared by a run alone (`dgps.algo.mdgps.supervised_update`) and a lockstep
batch (`dgps.algo.lockstep`): the eq. 13 training set of a run and its closed-form Sigma_theta."""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch

from dgps.policy.network import closed_form_covariance, supervised_targets

if TYPE_CHECKING:
    from dgps.algo.components import Components
    from dgps.lqg import LinearGaussianPolicy
    from dgps.task.sampling import SampleBatch

__all__ = ["eq13_targets", "fit_policy_covariance"]


def eq13_targets(comp: Components, samples: SampleBatch, local: LinearGaussianPolicy):
    """Step 9's training set: states x [S, dX], targets [S, dU], precisions [S, dU, dU] (unclipped)."""
    limit = comp.robot.torque_limit if comp.cfg.algo.clip_targets else None
    return supervised_targets(samples, local, drop_worst_k=comp.cfg.algo.drop_worst, action_limit=limit)


def fit_policy_covariance(comp: Components, prec: torch.Tensor, losses: torch.Tensor) -> float:
    """Step 9's end: Sigma_theta in closed form from the precisions; the loss of the last 50 steps."""
    pc = comp.cfg.task.policy
    comp.policy.action_cov.copy_(closed_form_covariance(prec, diagonal=True, min_var=pc.min_var)
                                 .to(comp.policy.action_cov))
    return float(losses[-50:].mean()) if len(losses) else float("nan")
