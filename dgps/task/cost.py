"""The reaching task's cost (paper eq. 14) and its batched quadratic expansions.

Per step t of a trajectory of T steps (index T-1 is the paper's final step x_T):

    stage  l(x, u) = w4 rho(gamma2 + |g|^2) + w5 |g|^2 + w6 max(d_safe - d(o), 0) + w7 |u|^2
    final  l(x, u) = w1 rho(gamma1 + |g|^2) + w2 |g|^2 + w3 max(d_safe - d(o), 0) + w7_final |u|^2

with rho = sqrt (planar3, the paper's first experiment) or rho = log (the Lorentzian rho-function of
the paper's second experiment, kind="lorentzian"). The paper has no control cost at T; `w7_final`
(default 0) keeps one optional. g is the end-effector pose relative to the target and
|g|^2 = sum_k g_weights[k] g_k^2 (default weights 1: position in metres and angles in radians count
alike; the paper says only "pose"). The same weighted norm enters the rho and the quadratic term.

d(o) is the signed distance (negative inside) from the end-effector point to the obstacle cylinder's
surface. The state holds o = ee - obstacle (positions), and the cylinder is vertical with its centre
at the obstacle position, so d is evaluated on the point o relative to a cylinder centred at the
origin: identical to evaluating `physics.signed_distance(obstacle_position + o, obstacle)` but needs
no per-condition data. Both backends are `physics.distance.signed_distance`: "analytic" (its
vectorized closed form for a finite cylinder, the default: ~1 ms for 12000 points) or "fcl"
(python-fcl point by point, ~0.1 s per 1000 points); tests check they agree.

The authors' kinds (task=planar3_authors; docs/authors_scenario.md 2.1, 2.2), chosen by
`target_kind` and `safe_kind`:

- target_kind "l1l2", their `evall1l2term` on g, with wp = l1l2_weights:
      weight_t [0.5 l2 sum_k wp_k g_k^2 + l1 sqrt(alpha + sum_k (wp_k g_k)^2)]
  (wp enters the quadratic linearly and the root squared), weight_t = l1l2_stage_weight at every
  step and l1l2_stage_weight + l1l2_final_weight at T-1. Their final term, zero-weighted before T-1,
  still evaluates to l1 sqrt(alpha) there: each step t < T-1 carries the constant
  l1l2_final_weight l1 sqrt(alpha) (no gradient; it shifts every cost value alike). Curvature:
  "auto" keeps the exact Hessian, weight_t [l1 (diag(wp^2)/r - (wp^2 g)(wp^2 g)'/r^3) + l2 diag(wp)],
  r the root: the authors' LQR uses it, and it is PSD (the root is the norm of (sqrt(alpha), wp g),
  convex), so no projection is needed; "majorize" gives the tangent upper bound as for rho = sqrt.
- safe_kind "per_axis", their `CostSafeDistance`: h_t = per_axis_slope sum_{i in x, y}
  max(0, s - |o_i|), s = per_axis_distance, about the obstacle's centre (o's x and y), weighted w6
  (w3 at T-1), linear with no curvature.
- safe_value_every_step (either safe kind): their ramps multiply the safe term's gradient only, so
  the value of their final term is added at every step. Here each step's safe VALUE is w3 h_t (with
  w3 = their 2e6 + 2e3: the final and the stage weight), its gradient w6 h_t' (w3 at T-1): samples'
  costs, the good/bad ranking and the expansions' c (Laplace costs) carry w3 h_t at every step, the
  expansions' l and L only w6 (w3 at T-1).

State layout (`StateLayout`): x = [q (n), qd (n), g (p), o (p)] with p = 3 (planar: x, y, yaw) or
p = 6 (spatial: position, rotation vector) or 12 (spatial with task.rotation = "matrix": position,
the 9 entries of R_rel - I); the positions of o are its first 2 (planar, the point
is (o_x, o_y, 0) in the arm's plane) or 3 components. Action u = joint torques (n).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from dgps.config import CostConfig
from dgps.lqg import QuadraticCost

__all__ = [
    "StateLayout",
    "ReachingCost",
    "CostExpansion",
]


@dataclass(frozen=True)
class StateLayout:
    """Index layout of x = [q, qd, g, o]; `planar` selects pose dimension 3, else 3 position
    components and `rot_dim` rotation ones (3: rotation vector; 9: the entries of R - I)."""

    n_joints: int
    planar: bool
    rot_dim: int = 3

    @property
    def pose_dim(self) -> int:
        return 3 if self.planar else 3 + self.rot_dim

    @property
    def dX(self) -> int:
        return 2 * self.n_joints + 2 * self.pose_dim

    @property
    def dU(self) -> int:
        return self.n_joints

    @property
    def g_slice(self) -> slice:
        s = 2 * self.n_joints
        return slice(s, s + self.pose_dim)

    @property
    def o_slice(self) -> slice:
        s = 2 * self.n_joints + self.pose_dim
        return slice(s, s + self.pose_dim)

    @property
    def o_pos_slice(self) -> slice:
        """Position components of o: (x, y) planar, (x, y, z) spatial."""
        s = self.o_slice.start
        return slice(s, s + (2 if self.planar else 3))


@dataclass(frozen=True, eq=False)
class CostExpansion:
    """Per-sample quadratic expansions: L [M, N, T, dZ, dZ], l [M, N, T, dZ], c [M, N, T]."""

    L: torch.Tensor
    l: torch.Tensor
    c: torch.Tensor


class ReachingCost:
    """Eq. 14 for a `StateLayout` and an obstacle cylinder of given radius and height.

    `config`: the weights, a `dgps.config.CostConfig` as `dgps.config.validate` / `validate_task`
    checked it (conf/task/*.yaml's task.cost; `dgps.config.compose(["task=arm7"]).task.cost`):
    kind "sqrt" | "lorentzian" (log instead of sqrt in the w1 and w4 terms); w7_final the control
    weight at the final step (the paper has none: 0); g_weights the per-component weights of
    |g|^2 (None: all 1, the 9 entries of a rotation matrix's R - I 1/2 each); hinge_length the
    length scale ell of the hinge's Gauss-Newton curvature w/ell n n' (None: d_safe; 0 or inf: no
    curvature); curvature "exact" keeps the autograd Hessian of the smooth part, "psd" clips its
    negative eigenvalues (needed for the non-convex Lorentzian), "majorize" replaces the rho
    term's Hessian by that of its tangent quadratic upper bound, whose minimizer is the target,
    "auto" = exact for sqrt, psd for lorentzian (see `expand`); distance "analytic" (torch) or
    "fcl" (python-fcl through `physics.distance`). target_kind "l1l2" and safe_kind "per_axis":
    the authors' terms (module docstring); curvature applies to l1l2 as to rho ("auto": exact).

    All methods are batched over leading dimensions and run in the dtype/device of their inputs
    (float64 recommended).
    """

    def __init__(self, config: CostConfig, layout: StateLayout, obstacle_radius: float, obstacle_height: float):
        self.config = config
        self.layout = layout
        self.obstacle_radius = float(obstacle_radius)
        self.obstacle_height = float(obstacle_height)
        p = layout.pose_dim
        # default weights 1; the 9 entries of R_rel - I weigh 1/2: |R - I|_F^2 / 2 = 4 sin^2(th / 2),
        # th^2 near the target, as the rotation vector's |phi|^2 = th^2
        gw = self.config.g_weights if self.config.g_weights is not None else (
            [1.0] * p if layout.planar or layout.rot_dim == 3 else [1.0] * 3 + [0.5] * layout.rot_dim)
        self._g_weights = tuple(float(v) for v in gw)
        c = self.config
        self._hinge_k = 0.0
        ell = c.d_safe if c.hinge_length is None else float(c.hinge_length)
        if 0 < ell < math.inf:
            self._hinge_k = 1.0 / ell  # times the hinge weight
        # l1l2 is convex (a norm of (sqrt(alpha), wp g) plus a PSD quadratic): "auto" keeps it exact
        self._psd = c.curvature == "psd" or (c.curvature == "auto" and c.target_kind == "rho" and c.kind == "lorentzian")
        self._majorize = c.curvature == "majorize"
        self._l1l2 = c.target_kind == "l1l2"
        self._per_axis = c.safe_kind == "per_axis"
        wp = c.l1l2_weights if c.l1l2_weights is not None else [1.0] * p
        self._l1l2_weights = tuple(float(v) for v in wp)
        from physics.distance import CylinderObstacle

        # the cylinder in the obstacle's own frame (o = ee - obstacle position)
        self._cylinder = CylinderObstacle(np.zeros(3), self.obstacle_radius, self.obstacle_height)

    # ------------------------------------------------------------------ inputs
    def _check(self, x: torch.Tensor, u: torch.Tensor | None) -> None:
        lay = self.layout
        if not torch.is_tensor(x) or x.shape[-1:] != (lay.dX,):
            raise ValueError(f"x: expected a tensor [..., {lay.dX}], got {getattr(x, 'shape', type(x))}")
        if not bool(torch.isfinite(x).all()):
            raise ValueError("x: contains non-finite values")
        if u is not None:
            if not torch.is_tensor(u) or u.shape[-1:] != (lay.dU,) or u.shape[:-1] != x.shape[:-1]:
                raise ValueError(f"u: expected a tensor {list(x.shape[:-1]) + [lay.dU]} matching x, "
                                 f"got {getattr(u, 'shape', type(u))}")
            if not bool(torch.isfinite(u).all()):
                raise ValueError("u: contains non-finite values")

    def _params(self, final: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """Per-point weights [..., 5]: (w_rho, w_quad, w_u, gamma, w_hinge) for target_kind "rho";
        (weight_t, constant, w_u, alpha, w_hinge) for "l1l2" (the constant: the authors' final term
        at t < T-1, see the module docstring); final is bool [...]."""
        c = self.config
        if self._l1l2:
            const = c.l1l2_final_weight * c.l1 * math.sqrt(c.l1l2_alpha)
            stage = [c.l1l2_stage_weight, const, c.w7, c.l1l2_alpha, c.w6]
            fin = [c.l1l2_stage_weight + c.l1l2_final_weight, 0.0, c.w7_final, c.l1l2_alpha, c.w3]
        else:
            stage = [c.w4, c.w5, c.w7, c.gamma2, c.w6]
            fin = [c.w1, c.w2, c.w7_final, c.gamma1, c.w3]
        stage = torch.tensor(stage, dtype=like.dtype, device=like.device)
        fin = torch.tensor(fin, dtype=like.dtype, device=like.device)
        return torch.where(final[..., None], fin, stage)

    def _final_mask(self, shape: torch.Size, device) -> torch.Tensor:
        """[..., T] bool, True at the last step (shape is x.shape[:-1], time last)."""
        m = torch.zeros(shape, dtype=torch.bool, device=device)
        m[..., -1] = True
        return m

    # ------------------------------------------------------------------ pieces
    def distance(self, x: torch.Tensor) -> torch.Tensor:
        """Signed EE-to-obstacle-surface distance d [...] from x [..., dX] (touching: d < 0)."""
        self._check(x, None)
        return self._distance(x)[0]

    def distance_and_gradient(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """d [...] and its gradient w.r.t. o's positions [..., 2 (planar) or 3] from x [..., dX]."""
        self._check(x, None)
        return self._distance(x)

    def _distance(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        op = x[..., self.layout.o_pos_slice]
        if self.layout.planar:  # the EE moves in the plane through the cylinder's centre
            op = torch.cat([op, torch.zeros_like(op[..., :1])], dim=-1)
        from physics.distance import signed_distance

        d, g = signed_distance(op.detach(), self._cylinder, method=self.config.distance)
        return d, g[..., : (2 if self.layout.planar else 3)]

    def _target_term(self, g: torch.Tensor, prm: torch.Tensor) -> torch.Tensor:
        """w_rho rho(gamma + |g|^2) + w_quad |g|^2: g [P, p], prm [P, 5] (w_rho, w_quad, w_u, gamma, w_hinge);
        target_kind "l1l2": `_l1l2_term`."""
        if self._l1l2:
            return self._l1l2_term(g, prm)
        gw = torch.tensor(self._g_weights, dtype=g.dtype, device=g.device)
        r2 = (gw * g * g).sum(-1)
        arg = prm[..., 3] + r2
        rho = torch.sqrt(arg) if self.config.kind == "sqrt" else torch.log(arg)
        return prm[..., 0] * rho + prm[..., 1] * r2

    def _l1l2_term(self, g: torch.Tensor, prm: torch.Tensor) -> torch.Tensor:
        """The authors' evall1l2term [P]: weight_t [0.5 l2 sum_k wp_k g_k^2 + l1 sqrt(alpha +
        sum_k (wp_k g_k)^2)] + constant; g [P, p], prm [P, 5] (weight_t, constant, w_u, alpha, w_hinge)."""
        c = self.config
        wp = torch.tensor(self._l1l2_weights, dtype=g.dtype, device=g.device)
        wg = wp * g
        root = torch.sqrt(prm[..., 3] + (wg * wg).sum(-1))
        quad = 0.5 * c.l2 * (wp * g * g).sum(-1)
        return prm[..., 0] * (quad + c.l1 * root) + prm[..., 1]

    def _l1l2_majorizer_hessian(self, g: torch.Tensor, prm: torch.Tensor) -> torch.Tensor:
        """Hessian [P, p, p] of the l1l2 term's tangent quadratic upper bound at g [P, p]: as for
        rho = sqrt (`_majorizer_hessian`), sqrt(alpha + s) is concave in s = sum_k (wp_k g_k)^2, so
        weight_t [l1 diag(wp^2) / sqrt(alpha + s0) + l2 diag(wp)]; its minimum lies at g = 0."""
        c = self.config
        wp = torch.tensor(self._l1l2_weights, dtype=g.dtype, device=g.device)
        root = torch.sqrt(prm[..., 3] + ((wp * g) ** 2).sum(-1))
        diag = c.l1 * wp * wp / root[:, None] + c.l2 * wp  # [P, p]
        return prm[..., 0, None, None] * torch.diag_embed(diag)

    def _majorizer_hessian(self, g: torch.Tensor, prm: torch.Tensor) -> torch.Tensor:
        """Hessian [P, p, p] of the target term's tangent quadratic upper bound at g [P, p].

        With s = sum_k w_k g_k^2 (W = diag(g_weights)), the term is w_rho phi(gamma + s) + w_quad s
        with phi = sqrt or log, concave: phi(gamma + s) <= phi(gamma + s0) + phi'(gamma + s0) (s - s0).
        The right side is quadratic in g, equals the term and its gradient at g0, lies above it
        everywhere, and has its minimum at g = 0 (the target); its Hessian is
        2 (w_rho phi'(gamma + s0) + w_quad) W. The exact Hessian has almost no curvature along g0
        itself (sqrt: w_rho gamma / (gamma + s0)^1.5), so its model decreases linearly through the
        target and past it."""
        gw = torch.tensor(self._g_weights, dtype=g.dtype, device=g.device)
        arg = prm[..., 3] + (gw * g * g).sum(-1)
        dphi = 0.5 / torch.sqrt(arg) if self.config.kind == "sqrt" else 1.0 / arg
        scale = 2.0 * (prm[..., 0] * dphi + prm[..., 1])
        return scale[:, None, None] * torch.diag(gw)

    def _smooth(self, x: torch.Tensor, u: torch.Tensor, prm: torch.Tensor) -> torch.Tensor:
        """Smooth part (target and control terms) of every point."""
        return self._target_term(x[..., self.layout.g_slice], prm) + prm[..., 2] * (u * u).sum(-1)

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, x: torch.Tensor, u: torch.Tensor, final: bool | torch.Tensor = False) -> torch.Tensor:
        """Cost of each point: x [..., dX], u [..., dU] -> l [...]; `final` (bool or bool [...])
        selects the final-step weights (w1, w2, w3, gamma1, w7_final)."""
        self._check(x, u)
        fin = torch.as_tensor(final, dtype=torch.bool, device=x.device).expand(x.shape[:-1])
        return self._evaluate(x, u, fin)

    def _evaluate(self, x, u, fin):
        prm = self._params(fin, x)
        return self._smooth(x, u, prm) + self._safe_value_weight(prm) * self._hinge(x)

    def _safe_value_weight(self, prm: torch.Tensor) -> torch.Tensor | float:
        """The safe term's weight in the cost VALUE [...]: w6 (w3 at T-1), or w3 at every step
        with safe_value_every_step (the authors' quirk)."""
        return self.config.w3 if self.config.safe_value_every_step else prm[..., 4]

    def _hinge(self, x: torch.Tensor) -> torch.Tensor:
        """The configured safe kind's unweighted hinge [...] from x [..., dX]: max(d_safe - d(o), 0)
        (signed_distance, m) or per_axis_slope times `per_axis_hinge` (per_axis)."""
        if self._per_axis:
            return self.config.per_axis_slope * self._per_axis_hinge(x)
        d, _ = self._distance(x)
        return torch.clamp(self.config.d_safe - d, min=0.0)

    def per_axis_hinge(self, x: torch.Tensor) -> torch.Tensor:
        """The authors' per-axis hinge h = sum_{i in x, y} max(0, s - |o_i|) (m), s = per_axis_distance,
        o = ee - obstacle centre, whatever safe_kind is configured: x [..., dX] -> [...] (trajectories
        [..., T, dX] -> [..., T]). Unweighted: no slope (per_axis_slope), no w6/w3."""
        self._check(x, None)
        return self._per_axis_hinge(x)

    def _per_axis_hinge(self, x: torch.Tensor) -> torch.Tensor:
        o = x[..., self.layout.o_pos_slice][..., :2]  # x and y (the authors' idx_to_use [0, 1])
        return torch.clamp(self.config.per_axis_distance - o.abs(), min=0.0).sum(-1)

    def evaluate_trajectory(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Per-step costs of trajectories: x [..., T, dX], u [..., T, dU] -> l [..., T]; the last
        step gets the final cost."""
        self._check(x, u)
        if x.dim() < 2:
            raise ValueError(f"x: expected [..., T, {self.layout.dX}], got {list(x.shape)}")
        return self._evaluate(x, u, self._final_mask(x.shape[:-1], x.device))

    def total(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Eq. 14 per trajectory: x [..., T, dX], u [..., T, dU] -> [...]."""
        return self.evaluate_trajectory(x, u).sum(-1)

    def safe_distance_cost(self, x: torch.Tensor) -> torch.Tensor:
        """The paper's Fig. 2/3/6 metric: the configured safe kind's hinge summed over the steps,
        unweighted (m; no w6/w3, no slope): sum_t max(d_safe - d(o_t), 0) (signed_distance) or
        sum_t `per_axis_hinge` (per_axis); x [..., T, dX] -> [...]."""
        if self._per_axis:
            return self.per_axis_hinge(x).sum(-1)
        return torch.clamp(self.config.d_safe - self.distance(x), min=0.0).sum(-1)

    def safe_cost_per_step(self, x: torch.Tensor) -> torch.Tensor:
        """The safe term's share of each step's cost value, as `evaluate_trajectory` adds it: the
        configured kind's hinge (slope included) times w6 (w3 at the last step), or w3 at every step
        with safe_value_every_step; x [..., T, dX] -> [..., T]."""
        self._check(x, None)
        if x.dim() < 2:
            raise ValueError(f"x: expected [..., T, {self.layout.dX}], got {list(x.shape)}")
        prm = self._params(self._final_mask(x.shape[:-1], x.device), x)
        return self._safe_value_weight(prm) * self._hinge(x)

    # ------------------------------------------------------------------ expansion
    def expand(self, x: torch.Tensor, u: torch.Tensor, per_sample: bool = False):
        """Quadratic expansions of eq. 14 around every sample point, batched.

        x [M, N, T, dX], u [M, N, T, dU]; z = [x; u], dZ = dX + dU. Around each sample's z0 the
        cost is l(z) ~ 0.5 z' L z + z' l + c (in z itself: L = H, l = grad - H z0,
        c = f(z0) - grad' z0 + 0.5 z0' H z0, so the model equals the cost and its gradient at z0).
        per_sample=False: the mean over the N samples of these models, a
        `dgps.lqg.QuadraticCost` [M, T, ...]; per_sample=True: a `CostExpansion` [M, N, T, ...].

        Smooth part: the target terms (rho and quadratic in g) by autograd over all M*N*T points
        at once (value, gradient, and the Hessian from one batched reverse pass per g component);
        with curvature "psd" (default for the Lorentzian, whose log is not convex) the g block's
        negative eigenvalues are clipped to 0. The control term w7 |u|^2 is quadratic: exact in
        closed form.

        Hinge w max(d_safe - d(o), 0), w = w6 (w3 at the final step), active where d < d_safe:
        gradient -w grad_d on o's positions (moving along grad_d, away from the obstacle, lowers
        the cost). Curvature: the exact Hessian is -w Hess(d), negative semidefinite for a convex
        obstacle, so it is dropped (Gauss-Newton: keep only first derivatives of the inner
        function d). Curvature zero would leave the local model linear along grad_d, with no
        minimizer: the LQG step would then be limited only by the KL bound. We add the rank-one
        PSD term (w / ell) grad_d grad_d' (ell = hinge_length, default d_safe), the smallest
        curvature that puts the model's minimum along grad_d a distance ell further from the
        obstacle, i.e. at or beyond the hinge's kink for any d >= 0. Set hinge_length to 0 (or
        inf) for no curvature. L stays PSD in every case. safe_kind "per_axis": the gradient only,
        no curvature (the authors'); safe_value_every_step: c carries the value w3 h at every step,
        l and L the gradient weighted w6 (w3 at T-1) (`_safe_expansion`).
        """
        self._check(x, u)
        if x.dim() != 4:
            raise ValueError(f"x: expected [M, N, T, {self.layout.dX}], got {list(x.shape)}")
        M, N, T = x.shape[:3]
        blocks, c = self._expand_blocks(x.reshape(-1, x.shape[-1]), u.reshape(-1, u.shape[-1]),
                                        self._final_mask(x.shape[:-1], x.device).reshape(-1))
        dZ = self.layout.dX + self.layout.dU
        # assemble the block-sparse expansions, averaging block by block (never materializes
        # [M, N, T, dZ, dZ] unless per_sample is asked for)
        lead = (M, N, T) if per_sample else (M, T)
        L = x.new_zeros(*lead, dZ, dZ)
        lv = x.new_zeros(*lead, dZ)
        for s, Hb, lb in blocks:
            k = s.stop - s.start
            Hb = Hb.reshape(M, N, T, k, k)
            lb = lb.reshape(M, N, T, k)
            if not per_sample:
                Hb, lb = Hb.mean(1), lb.mean(1)
            L[..., s, s] += Hb
            lv[..., s] += lb
        c = c.reshape(M, N, T)
        if per_sample:
            return CostExpansion(L, lv, c)

        return QuadraticCost(L, lv, c.mean(1))

    def _expand_blocks(self, x, u, fin):
        """Expansions of every point as diagonal blocks: x [P, dX], u [P, dU], fin bool [P] ->
        ([(slice of z, L_b [P, k, k], l_b [P, k]) for the g, u and o-position blocks], c [P]).
        The cost is separable in g, u and o's position, so L has no other entries."""
        lay = self.layout
        dX, dZ, p = lay.dX, lay.dX + lay.dU, lay.pose_dim
        prm = self._params(fin, x)

        # target term in g: value, gradient and Hessian by autograd; points are independent, so
        # one reverse pass per g component over the whole batch gives every point's Hessian
        # (measured ~3x faster than vmap(jacfwd(jacrev)) here)
        gs = lay.g_slice
        with torch.enable_grad():
            gv = x[:, gs].detach().requires_grad_(True)
            val_g = self._target_term(gv, prm)
            # the majorizer's Hessian is closed-form: no second reverse pass for it
            (grad_g,) = torch.autograd.grad(val_g.sum(), gv, create_graph=not self._majorize)
            if not self._majorize:
                rows = [torch.autograd.grad(grad_g[:, k].sum(), gv, retain_graph=k + 1 < p)[0] for k in range(p)]
        if self._majorize:
            H_g = (self._l1l2_majorizer_hessian if self._l1l2 else self._majorizer_hessian)(gv.detach(), prm)
        else:
            H_g = torch.stack(rows, 1)
            H_g = 0.5 * (H_g + H_g.mT)
        if self._psd and not self._majorize:  # the smooth part is separable in g and u: projecting the g block suffices
            ev, V = torch.linalg.eigh(H_g)
            H_g = (V * ev.clamp_min(0.0)[..., None, :]) @ V.mT
            H_g = 0.5 * (H_g + H_g.mT)
        grad_g = grad_g.detach()

        # control term w_u |u|^2 (quadratic: exact in closed form)
        wu = prm[:, 2]
        H_u = 2 * wu[:, None, None] * torch.eye(lay.dU, dtype=x.dtype, device=x.device)
        grad_u = 2 * wu[:, None] * u

        grad_o, H_o, val_o = self._safe_expansion(x, prm)
        val = val_g.detach() + wu * (u * u).sum(-1) + val_o
        c = val
        blocks = []
        for s, Hb, gb, zb in ((gs, H_g, grad_g, x[:, gs]), (slice(dX, dZ), H_u, grad_u, u),
                              (lay.o_pos_slice, H_o, grad_o, x[:, lay.o_pos_slice])):
            Hz = (Hb @ zb[:, :, None])[..., 0]
            blocks.append((s, Hb, gb - Hz))  # l = grad - H z0
            c = c - (gb * zb).sum(-1) + 0.5 * (zb * Hz).sum(-1)
        return blocks, c

    def _safe_expansion(self, x: torch.Tensor, prm: torch.Tensor):
        """The safe term's gradient [P, k] and Hessian [P, k, k] in o's position components (k = 2
        planar, 3 spatial) and its value [P] at x [P, dX]; prm [P, 5].

        signed_distance: Gauss-Newton with the rank-one curvature (w / ell) grad_d grad_d' (see
        `expand`). per_axis: gradient w slope (-sign o_i) on o's x and y inside their bands, no
        curvature (the authors' has none: the hinge is piecewise linear). The gradient's weight w is
        w6 (w3 at T-1); the value's is `_safe_value_weight` (w3 at every step with
        safe_value_every_step, the authors' quirk: c carries it, l and L do not)."""
        c = self.config
        w_val = self._safe_value_weight(prm)
        if self._per_axis:
            o = x[:, self.layout.o_pos_slice]
            inside = (o.abs() < c.per_axis_distance).to(x.dtype)
            inside[:, 2:] = 0.0  # x and y only (spatial: z never)
            grad_o = -(prm[:, 4] * c.per_axis_slope)[:, None] * inside * torch.sign(o)
            H_o = x.new_zeros(*grad_o.shape, grad_o.shape[-1])
            return grad_o, H_o, w_val * (c.per_axis_slope * self._per_axis_hinge(x))
        # hinge on the signed distance (Gauss-Newton, see `expand`)
        d, gd = self._distance(x)
        w = prm[:, 4] * (d < c.d_safe).to(x.dtype)
        grad_o = -w[:, None] * gd
        H_o = (w * self._hinge_k)[:, None, None] * gd[:, :, None] * gd[:, None, :]
        if c.safe_value_every_step:
            return grad_o, H_o, w_val * torch.clamp(c.d_safe - d, min=0.0)
        return grad_o, H_o, w * (c.d_safe - d)


def mean_expansion_over_usable(cost_model: Any, samples: Any):
    """Quadratic cost [M, T, ...] averaged over each condition's usable samples only.

    cost_model: a `ReachingCost`; samples: a `SampleBatch` [M, N, T, ...]. A failed
    sample's frozen (zeroed) states would otherwise pull the expansion towards the origin. A
    condition with no usable sample gets the plain mean (its update is then meaningless anyway and
    the dynamics fit refuses it).
    """
    ok = samples.usable()  # [M, N]
    if bool(ok.all()):
        return cost_model.expand(samples.x, samples.u)
    e = cost_model.expand(samples.x.nan_to_num(), samples.u.nan_to_num(), per_sample=True)
    use = torch.where(ok.any(1, keepdim=True), ok, torch.ones_like(ok))  # [M, N]
    w = use.to(e.L.dtype) / use.sum(1, keepdim=True)

    def avg(t: torch.Tensor) -> torch.Tensor:  # [M, N, T, ...] -> [M, T, ...]
        shape = (*use.shape, *([1] * (t.dim() - 2)))
        return (w.view(shape) * torch.where(use.view(shape), t, torch.zeros_like(t))).sum(1)

    return QuadraticCost(avg(e.L), avg(e.l), avg(e.c))
