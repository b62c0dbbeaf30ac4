"""The dual solver's sweep behind one interface: `SweepBackend`, and its torch reference.

A sweep evaluates candidate multipliers (eta, omega, nu) [R, C] of R conditions at once: for
each candidate the Lagrangian minimizer of the augmented cost (backward pass), its state
marginals (forward pass), its KLs to the references and its expected cost. `TorchSweep` here is
the readable reference (backward.py, forward.py, kl.py, a Python loop over t); the fused Warp
kernel beside it is `dgps.lqg.fused.WarpSweep`. `dgps.lqg.backends.sweep_backend` picks one by
name; tests/test_lqg_fused.py checks them against each other quantity by quantity.
"""
from __future__ import annotations

from typing import Protocol

import torch

from dgps.lqg.backward import BatchedPolicy, backward_pass_batched, stack_terms
from dgps.lqg.forward import expected_cost_batched, state_marginals
from dgps.lqg.kl import kl_terms, policy_log_density_quadratic

__all__ = ["SweepBackend", "TorchSweep", "term_weights", "multiplier_roles", "MULTIPLIER_ORDERS"]

# Which multiplier weighs which reference in the augmented cost (docs/authors_scenario.md 2.5):
# "paper" [C + eta P(pbar) + omega P(g) - nu P(b)] / (eta + omega - nu), the Lagrangian of
# section 3.4; "authors" the authors' code, whose call and signature of compute_traj_cost swap
# omega and nu: [C + eta P(pbar) + nu P(g) - omega P(b)] / (eta + nu - omega). Either way omega
# keeps the good constraint's dual update and nu the bad one's.
MULTIPLIER_ORDERS = ("paper", "authors")


class SweepBackend(Protocol):
    """One batched sweep of the dual solver over a problem `prob` (`dgps.lqg.dual._Problem`:
    dyn, cost, prior, good, bad, all M-batched; good / bad may be None; pull / push the g and b
    of the augmented cost, multiplier_order who weighs them: `multiplier_roles`).

    Built once per problem from `prob`; `for_subset` gives the sweep of a problem made by
    `prob.select` (same data, a subset of the conditions, maybe without bad). `__call__` takes
    multipliers [R, C] for the conditions `rows` (long [R], indices into `prob`) and returns
    ({"kl_prior", "kl_good", "kl_bad", "cost", "ok"}: [R, C] tensors, zeros where not ok,
    kl_good / kl_bad zeros without good / bad; the policies as a BatchedPolicy [R, C, ...] when
    want_policy, else None)."""

    name: str

    def for_subset(self, prob) -> "SweepBackend": ...

    def __call__(self, prob, eta: torch.Tensor, omega: torch.Tensor, nu: torch.Tensor,
                 rows: torch.Tensor, want_policy: bool) -> tuple[dict, BatchedPolicy | None]: ...


def multiplier_roles(eta, omega, nu, order: str = "paper"):
    """(D, w_g, w_b) [...]: the divisor and the (undivided) weights of -log g and -log b for
    multipliers [...] in `order` (MULTIPLIER_ORDERS): "paper" D = eta + omega - nu, w_g = omega,
    w_b = -nu; "authors" D = eta + nu - omega, w_g = nu, w_b = -omega."""
    if order == "paper":
        return eta + omega - nu, omega, -nu
    if order == "authors":
        return eta + nu - omega, nu, -omega
    raise ValueError(f"multiplier_order: expected one of {MULTIPLIER_ORDERS}, got {order!r}")


def term_weights(eta, omega, nu, with_good: bool, with_bad: bool, order: str = "paper"):
    """(w [..., n_terms], valid): the weights of the cost and of each -log q term, divided by
    D (valid where D > 0; elsewhere divided by 1): [1, eta, w_g, w_b] / D with D, w_g, w_b of
    `multiplier_roles` (paper: [1, eta, omega, -nu] / (eta + omega - nu)), without the w_g / w_b
    column when no g / b term is in the cost."""
    D, w_g, w_b = multiplier_roles(eta, omega, nu, order)
    valid = D > 0
    Ds = torch.where(valid, D, torch.ones_like(D))
    cols = [torch.ones_like(eta), eta]
    if with_good:
        cols.append(w_g)
    if with_bad:
        cols.append(w_b)
    return torch.stack(cols, -1) / Ds.unsqueeze(-1), valid


class TorchSweep:
    """The reference sweep: batched torch backward pass, forward pass and KLs (any dtype, any
    device). Holds the stacked quadratic terms [M, T, n_terms, dZ + 1, dZ + 1] of its problem."""

    name = "torch"

    @torch.no_grad()  # the problem's data are constants (the fused sweep detaches them too)
    def __init__(self, prob):
        # the references of the augmented cost: pbar, then g and b where a multiplier weighs
        # them (prob.pull / prob.push: the constraints' g and b, or with the authors' order the
        # g (b) that nu (omega) weighs without a good (bad) constraint)
        refs = [prob.prior] + [q for q in (prob.pull, prob.push) if q is not None]
        self.stacked = stack_terms(prob.cost, [policy_log_density_quadratic(q) for q in refs], prob.dyn.dX)

    def for_subset(self, prob) -> "TorchSweep":
        return TorchSweep(prob)

    @torch.no_grad()
    def __call__(self, prob, eta, omega, nu, rows: torch.Tensor, want_policy: bool):
        view = lambda o: None if o is None else o.select(rows)  # noqa: E731
        dyn, prior, good, bad, cost = (view(o) for o in (prob.dyn, prob.prior, prob.good,
                                                          prob.bad, prob.cost))
        w, valid = term_weights(eta, omega, nu, prob.pull is not None, prob.push is not None,
                                prob.multiplier_order)
        bp = backward_pass_batched(dyn, self.stacked[rows], w, valid)
        mu, S = state_marginals(bp.K, bp.k, bp.cov, dyn, batch_dims=1)
        args = (bp.K, bp.k, bp.cov, bp.logdet, mu, S)
        zero = torch.zeros_like(eta)
        out = {"kl_prior": kl_terms(*args, prior, batch_dims=1).sum(-1),
               "kl_good": zero if good is None else kl_terms(*args, good, 1).sum(-1),
               "kl_bad": zero if bad is None else kl_terms(*args, bad, 1).sum(-1),
               "cost": expected_cost_batched(bp.K, bp.k, bp.cov, mu, S, cost, 1)}
        del mu, S, args
        ok = bp.ok & torch.isfinite(out["kl_prior"]) & torch.isfinite(out["kl_good"]) & \
            torch.isfinite(out["kl_bad"]) & torch.isfinite(out["cost"])
        out["ok"] = ok
        for n in ("kl_prior", "kl_good", "kl_bad", "cost"):
            out[n] = torch.where(ok, out[n], torch.zeros_like(out[n]))
        return out, (bp if want_policy else None)
