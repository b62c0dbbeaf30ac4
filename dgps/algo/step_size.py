"""The MDGPS step-size rule and the authors' optional adaptation of the dualist bounds.

eps_i = base_kl_step * step_mult_i * T. After each iteration the multiplier follows the ratio of
the improvement the local model predicted to the improvement actually obtained (docs/design.md section 3.8).
"""
from __future__ import annotations

import torch


def update_step_mult(
    step_mult: torch.Tensor,
    cost_prev_pbar_prev_dyn: torch.Tensor,
    cost_prev_new_prev_dyn: torch.Tensor,
    cost_cur_pbar_cur_dyn: torch.Tensor,
    min_step_mult: float = 0.5,
    max_step_mult: float = 3.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of the rule, per condition ([M] tensors).

    predicted = cost(old pbar) - cost(old new controller), both under the old dynamics;
    actual    = cost(old pbar, old dynamics) - cost(current pbar, current dynamics);
    new_mult  = predicted / (2 max(1e-4, predicted - actual)), clipped to [0.1, 5];
    step_mult = clip(new_mult * step_mult, min_step_mult, max_step_mult).
    Returns (step_mult, predicted, actual). Non-finite inputs leave that condition's multiplier unchanged.
    """
    predicted = cost_prev_pbar_prev_dyn - cost_prev_new_prev_dyn
    actual = cost_prev_pbar_prev_dyn - cost_cur_pbar_cur_dyn
    new_mult = predicted / (2.0 * torch.clamp(predicted - actual, min=1e-4))
    new_mult = torch.clamp(new_mult, 0.1, 5.0)
    updated = torch.clamp(new_mult * step_mult, min_step_mult, max_step_mult)
    ok = torch.isfinite(updated)
    return torch.where(ok, updated, step_mult), predicted, actual
