"""Trajectory-distribution core and batched dualist LQG solver (docs/design.md section 3, paper eqs. 6-12).

Pure torch; imports no simulator. Shapes are batch-first: M conditions, T steps, dX, dU, dZ = dX + dU.
"""
from dgps.lqg.backward import BatchedPolicy, backward_pass, backward_pass_batched, stack_terms
from dgps.lqg.dual import DualistResult, dualist_update, evaluate_multipliers
from dgps.lqg.forward import expected_cost, expected_cost_batched, forward_pass, state_marginals
from dgps.lqg.kl import kl_divergence, kl_divergence_per_t, kl_terms, policy_log_density_quadratic
from dgps.lqg.types import LinearGaussianDynamics, LinearGaussianPolicy, QuadraticCost

__all__ = [
    "LinearGaussianPolicy", "LinearGaussianDynamics", "QuadraticCost",
    "forward_pass", "expected_cost", "expected_cost_batched", "state_marginals",
    "kl_divergence", "kl_divergence_per_t", "kl_terms", "policy_log_density_quadratic",
    "backward_pass", "backward_pass_batched", "BatchedPolicy", "stack_terms",
    "dualist_update", "DualistResult", "evaluate_multipliers",
]
