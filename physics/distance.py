"""Signed distance to vertical cylinder obstacles: python-fcl (reference) and pure torch (fast path).

Sign convention: d > 0 outside the obstacle, d < 0 inside, d = 0 on its surface; the gradient
with respect to the query point is the unit vector from the nearest surface point s to the point
p, i.e. grad = (p - s) / d in both cases (outward outside, towards the surface inside).

How python-fcl 0.7 reports it (checked in tests/test_distance.py): a plain distance request
between a zero-radius sphere and a cylinder uses fcl's closed-form sphere-cylinder routine and is
exact outside (to ~1e-16), but returns -1 once the shapes touch; the signed-distance request
returns the negative penetration depth from GJK/EPA, good to ~1e-6 m inside, while *outside* it
goes through GJK and can be off by up to ~1e-2 m near the caps. `signed_distance` therefore asks
the plain request first and the signed one only for points inside.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

__all__ = ["CylinderObstacle", "cylinder_signed_distance", "signed_distance", "signed_distance_links"]

_DEGENERATE = 1e-12  # |d| below this: nearest point ~ query point, use the analytic normal


@dataclass(frozen=True, eq=False)
class CylinderObstacle:
    """A solid cylinder with a vertical (base-frame z) axis.

    position: [3] centre of the cylinder (midpoint of its axis) in the base frame, m;
    radius > 0, height > 0 (full length along z), m.
    """

    position: np.ndarray
    radius: float
    height: float
    _fcl: object = field(init=False, repr=False, default=None)

    def __post_init__(self):
        raw = self.position.detach().cpu().numpy() if torch.is_tensor(self.position) else self.position
        pos = np.array(raw, dtype=np.float64).reshape(-1)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise ValueError(f"position must be 3 finite numbers [x, y, z], got {self.position!r}")
        for name in ("radius", "height"):
            try:
                v = float(getattr(self, name))
            except (TypeError, ValueError):
                v = float("nan")
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        pos.setflags(write=False)
        object.__setattr__(self, "position", pos)

    def __getstate__(self):  # fcl objects do not pickle; rebuild on demand
        return {"position": self.position, "radius": self.radius, "height": self.height, "_fcl": None}

    def __setstate__(self, state):
        for k, v in state.items():
            object.__setattr__(self, k, v)

    def fcl_object(self):
        """The obstacle as an fcl.CollisionObject (built once, reused)."""
        if self._fcl is None:
            import fcl

            obj = fcl.CollisionObject(fcl.Cylinder(self.radius, self.height), fcl.Transform(self.position.copy()))
            object.__setattr__(self, "_fcl", obj)
        return self._fcl

    def mesh(self, sections: int = 32):
        """trimesh of the obstacle in the base frame (for drawing)."""
        import trimesh

        m = trimesh.creation.cylinder(radius=self.radius, height=self.height, sections=sections)
        m.apply_translation(self.position)
        return m


def _check_points(points) -> torch.Tensor:
    if not torch.is_tensor(points):
        points = torch.as_tensor(np.asarray(points, dtype=np.float64))
    if points.ndim == 0 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape [..., 3], got {tuple(points.shape)}")
    if not torch.is_floating_point(points):
        points = points.to(torch.float64)
    return points


def _check_obstacle(obstacle) -> CylinderObstacle:
    if not isinstance(obstacle, CylinderObstacle):
        raise ValueError(f"obstacle must be a CylinderObstacle, got {type(obstacle).__name__}")
    return obstacle


def cylinder_signed_distance(points, obstacle: CylinderObstacle) -> tuple[torch.Tensor, torch.Tensor]:
    """Closed-form signed distance, vectorized torch (any device; autograd-safe).

    points [..., 3] -> (d [...], grad [..., 3]) in the points' dtype/device. With dr = r - R
    (r the distance to the axis) and dz = |z - z_c| - H/2: d = |(dr, dz)| when both are positive
    (nearest point on a rim), else max(dr, dz). On the axis the radial direction is taken as +x,
    at the mid-plane the axial one as +z.
    """
    p = _check_points(points)
    ob = _check_obstacle(obstacle)
    q = p - torch.tensor(ob.position.tolist(), dtype=p.dtype, device=p.device)
    rsq = q[..., 0] ** 2 + q[..., 1] ** 2
    on_axis = rsq <= 0
    r = torch.where(on_axis, torch.zeros_like(rsq), torch.sqrt(torch.where(on_axis, torch.ones_like(rsq), rsq)))
    r_safe = torch.where(on_axis, torch.ones_like(r), r)
    ux = torch.where(on_axis, torch.ones_like(r), q[..., 0] / r_safe)
    uy = torch.where(on_axis, torch.zeros_like(r), q[..., 1] / r_safe)
    sz = torch.where(q[..., 2] >= 0, torch.ones_like(r), -torch.ones_like(r))
    dr = r - ob.radius
    dz = q[..., 2].abs() - 0.5 * ob.height
    rim = (dr > 0) & (dz > 0)
    one = torch.ones_like(dr)
    hyp = torch.hypot(torch.where(rim, dr, one), torch.where(rim, dz, one))
    d = torch.where(rim, hyp, torch.maximum(dr, dz))
    side = dr >= dz
    w_r = torch.where(rim, dr / hyp, torch.where(side, one, torch.zeros_like(dr))).detach()
    w_z = torch.where(rim, dz / hyp, torch.where(side, torch.zeros_like(dr), one)).detach()
    grad = torch.stack([w_r * ux.detach(), w_r * uy.detach(), w_z * sz], dim=-1)
    grad = grad + 0.0 * d.detach().unsqueeze(-1)  # NaN input -> NaN gradient, not a fake direction
    return d, grad


def _fcl_point_distances(P: np.ndarray, obstacle: CylinderObstacle) -> tuple[np.ndarray, np.ndarray]:
    """P [K, 3] float64 -> (d [K], nearest surface points [K, 3]) by python-fcl."""
    import fcl

    cyl = obstacle.fcl_object()
    probe = fcl.CollisionObject(fcl.Sphere(0.0), fcl.Transform())
    plain = fcl.DistanceRequest(enable_nearest_points=True)
    signed = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=True)
    d = np.empty(len(P))
    s = np.empty((len(P), 3))
    finite = np.isfinite(P).all(axis=1)
    for k in range(len(P)):
        if not finite[k]:  # fcl would call a NaN point "inside"; propagate NaN instead
            d[k], s[k] = np.nan, np.nan
            continue
        probe.setTranslation(P[k])
        res = fcl.DistanceResult()
        dk = fcl.distance(probe, cyl, plain, res)
        if dk < 0:  # touching or inside: plain request gives -1, ask for the penetration depth
            res = fcl.DistanceResult()
            dk = fcl.distance(probe, cyl, signed, res)
            dk = min(dk, 0.0)
        d[k] = dk
        s[k] = res.nearest_points[1]
    return d, s


class _FclDistance(torch.autograd.Function):
    """Lets d take part in autograd with the geometric gradient computed alongside it."""

    @staticmethod
    def forward(ctx, points, d, grad):
        ctx.save_for_backward(grad)
        return d.clone()

    @staticmethod
    def backward(ctx, g_out):
        (grad,) = ctx.saved_tensors
        return g_out.unsqueeze(-1) * grad, None, None


def signed_distance(points, obstacle: CylinderObstacle, method: str = "fcl") -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance from points to the obstacle surface and its gradient.

    points [..., 3] (tensor or array-like) -> (d [...], grad [..., 3]) in the points' dtype and
    device. method="fcl" (default) queries python-fcl point by point on the CPU (one reused probe
    object, one transform update per point); method="analytic" is `cylinder_signed_distance`.
    d is differentiable with respect to points (backward uses grad).
    """
    p = _check_points(points)
    ob = _check_obstacle(obstacle)
    if method == "analytic":
        return cylinder_signed_distance(p, ob)
    if method != "fcl":
        raise ValueError(f"method must be 'fcl' or 'analytic', got {method!r}")
    P = p.detach().reshape(-1, 3).to("cpu", torch.float64).numpy()
    d_np, s_np = _fcl_point_distances(P, ob)
    diff = P - s_np
    grad_np = np.empty_like(P)
    ok = ~(np.abs(d_np) <= _DEGENERATE)  # NaN rows (non-finite input) stay NaN
    grad_np[ok] = diff[ok] / d_np[ok, None]
    if not ok.all():  # on the surface: fcl's nearest point is the point itself
        _, g_ana = cylinder_signed_distance(torch.as_tensor(P[~ok]), ob)
        grad_np[~ok] = g_ana.numpy()
    d = torch.as_tensor(d_np, dtype=p.dtype, device=p.device).reshape(p.shape[:-1])
    grad = torch.as_tensor(grad_np, dtype=p.dtype, device=p.device).reshape(p.shape)
    if p.requires_grad:
        d = _FclDistance.apply(p, d, grad)
    return d, grad


def signed_distance_links(robot, q, obstacle: CylinderObstacle) -> torch.Tensor:
    """Signed distance between every collision shape of `robot` and the obstacle, by python-fcl.

    q [..., n] -> d [..., S] (S = len(robot.collision_shapes), same order), float64 on q's
    device. Negative values are fcl's (EPA) penetration depths. For metrics; not differentiable.
    """
    import fcl

    from robots.geometry import shape_geometry

    ob = _check_obstacle(obstacle)
    T = robot.shape_poses(q).detach().to("cpu", torch.float64)  # [..., S, 4, 4]
    lead, S = T.shape[:-3], T.shape[-3]
    T = T.reshape(-1, S, 4, 4).numpy()
    objs = [fcl.CollisionObject(shape_geometry(s), fcl.Transform()) for s in robot.collision_shapes]
    cyl = ob.fcl_object()
    plain = fcl.DistanceRequest()
    signed = fcl.DistanceRequest(enable_signed_distance=True)
    out = np.empty((T.shape[0], S))
    for b in range(T.shape[0]):
        for k, obj in enumerate(objs):
            obj.setTransform(fcl.Transform(T[b, k, :3, :3], T[b, k, :3, 3]))
            dk = fcl.distance(obj, cyl, plain, fcl.DistanceResult())
            if dk < 0:
                dk = min(fcl.distance(obj, cyl, signed, fcl.DistanceResult()), 0.0)
            out[b, k] = dk
    dev = q.device if torch.is_tensor(q) else "cpu"
    return torch.as_tensor(out, dtype=torch.float64, device=dev).reshape(*lead, S)
