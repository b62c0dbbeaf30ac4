"""`physics.distance`: signed distance to vertical cylinders, python-fcl and closed form.

References: hand-computed point-to-cylinder distances (radial, cap, rim, inside), float64
central finite differences, and, for the links, distances between parallel / perpendicular
cylinders worked out by hand.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dgps.dynamics.central_differences import central_jacobian
from physics.distance import CylinderObstacle, cylinder_signed_distance, signed_distance, signed_distance_links

F64 = torch.float64
OB = CylinderObstacle([0.6, -0.05, 0.1], radius=0.05, height=0.4)  # z in [-0.1, 0.3]

# (point, exact signed distance, exact gradient)
CASES = [
    ((0.75, -0.05, 0.0), 0.10, (1, 0, 0)),  # radially outside
    ((0.6, 0.05, 0.2), 0.05, (0, 1, 0)),  # radially outside, other side
    ((0.6, -0.05, 0.5), 0.20, (0, 0, 1)),  # above the cap, on the axis
    ((0.62, -0.04, -0.3), 0.20, (0, 0, -1)),  # below the bottom cap
    ((0.6 + 0.08, -0.05, 0.34), math.hypot(0.03, 0.04), (0.6, 0, 0.8)),  # beyond the rim
    ((0.63, -0.05, 0.1), -0.02, (1, 0, 0)),  # inside, nearest the side
    ((0.6, -0.06, 0.29), -0.01, (0, 0, 1)),  # inside, nearest the top cap
]


def random_points(n, seed=0, half=(0.15, 0.15, 0.4)):
    rng = np.random.default_rng(seed)
    return torch.as_tensor(OB.position + rng.uniform(-1, 1, (n, 3)) * np.asarray(half))


def smooth_mask(p, margin=2e-3):
    """Points away from the SDF's kinks: the axis, and inside where side and cap tie."""
    q = p - torch.as_tensor(OB.position.copy())
    dr = q[:, :2].norm(dim=1) - OB.radius
    dz = q[:, 2].abs() - OB.height / 2
    inside = (dr < 0) & (dz < 0)
    return ~(inside & (((dr - dz).abs() < margin) | (q[:, :2].norm(dim=1) < margin) | (q[:, 2].abs() < margin)))


@pytest.mark.parametrize("method", ["analytic", "fcl"])
def test_known_points(method):
    P = torch.tensor([c[0] for c in CASES], dtype=F64)
    d, g = signed_distance(P, OB, method=method)
    tol = 1e-12 if method == "analytic" else 2e-6  # fcl's EPA penetration depth is approximate
    torch.testing.assert_close(d, torch.tensor([c[1] for c in CASES], dtype=F64), atol=tol, rtol=0)
    torch.testing.assert_close(g, torch.tensor([c[2] for c in CASES], dtype=F64),
                               atol=1e-9 if method == "analytic" else 3e-2, rtol=0)


def test_fcl_reports_penetration_as_documented():
    """python-fcl 0.7: the plain request gives -1 when touching, the signed one the depth."""
    import fcl

    probe = fcl.CollisionObject(fcl.Sphere(0.0), fcl.Transform(np.array([0.63, -0.05, 0.1])))
    plain = fcl.distance(probe, OB.fcl_object(), fcl.DistanceRequest(), fcl.DistanceResult())
    signed = fcl.distance(probe, OB.fcl_object(), fcl.DistanceRequest(enable_signed_distance=True),
                          fcl.DistanceResult())
    assert plain == -1.0
    assert signed == pytest.approx(-0.02, abs=2e-6)


def test_analytic_gradient_matches_finite_differences():
    P = random_points(2000, seed=1)
    P = P[smooth_mask(P)]
    _, g = cylinder_signed_distance(P, OB)
    h = 1e-6
    fd = central_jacobian(lambda p: cylinder_signed_distance(p, OB)[0], P, h)
    torch.testing.assert_close(g, fd, atol=1e-6, rtol=0)
    torch.testing.assert_close(g.norm(dim=1), torch.ones(len(P), dtype=F64), atol=1e-12, rtol=0)


def test_analytic_autograd_agrees_with_returned_gradient():
    P = random_points(500, seed=2)
    P = P[smooth_mask(P)].requires_grad_(True)
    d, g = cylinder_signed_distance(P, OB)
    d.sum().backward()
    torch.testing.assert_close(P.grad, g, atol=1e-12, rtol=0)
    # the kinks do not produce NaN gradients (on the axis, at the mid-plane, on the rim)
    K = torch.tensor([[0.6, -0.05, 0.1], [0.6, -0.05, 0.5], [0.65, -0.05, 0.3]], dtype=F64, requires_grad=True)
    dk, gk = cylinder_signed_distance(K, OB)
    dk.sum().backward()
    assert torch.isfinite(K.grad).all() and torch.isfinite(gk).all()


def test_fcl_matches_analytic_inside_and_outside():
    P = random_points(3000, seed=3, half=(0.07, 0.07, 0.25))
    d_f, g_f = signed_distance(P, OB, method="fcl")
    d_a, g_a = cylinder_signed_distance(P, OB)
    out = d_a > 0
    assert 200 < int((~out).sum()) < 2800  # both regimes are exercised
    assert torch.equal(d_f > 0, out)
    torch.testing.assert_close(d_f[out], d_a[out], atol=1e-12, rtol=0)
    torch.testing.assert_close(d_f[~out], d_a[~out], atol=2e-6, rtol=0)
    torch.testing.assert_close(g_f[out], g_a[out], atol=1e-8, rtol=0)
    m = ~out & smooth_mask(P)
    torch.testing.assert_close(g_f[m], g_a[m], atol=3e-2, rtol=0)


def test_fcl_gradient_matches_finite_differences_outside():
    P = random_points(300, seed=4)
    P = P[cylinder_signed_distance(P, OB)[0] > 1e-3]
    _, g = signed_distance(P, OB)
    h = 1e-6
    fd = central_jacobian(lambda p: signed_distance(p, OB)[0], P, h)
    torch.testing.assert_close(g, fd, atol=1e-6, rtol=0)


def test_shapes_dtypes_and_autograd_through_fcl():
    P = random_points(10, seed=5).reshape(2, 5, 3).float().requires_grad_(True)
    d, g = signed_distance(P, OB)
    assert d.shape == (2, 5) and g.shape == (2, 5, 3) and d.dtype == torch.float32
    (3.0 * d).sum().backward()
    torch.testing.assert_close(P.grad, 3.0 * g)


def test_bad_input_raises():
    with pytest.raises(ValueError, match=r"points must have shape \[\.\.\., 3\]"):
        signed_distance(torch.zeros(4, 2), OB)
    with pytest.raises(ValueError, match="method"):
        signed_distance(torch.zeros(4, 3), OB, method="exact")
    with pytest.raises(ValueError, match="radius"):
        CylinderObstacle([0, 0, 0], radius=0.0, height=1.0)
    with pytest.raises(ValueError, match="position"):
        CylinderObstacle([0, 0], radius=0.1, height=1.0)
    with pytest.raises(ValueError, match="obstacle"):
        signed_distance(torch.zeros(4, 3), (0.0, 0.0, 0.1))


def test_obstacle_from_tensor_pickles_and_nan_points_propagate():
    import pickle

    ob = CylinderObstacle(torch.tensor([0.6, -0.05, 0.1], dtype=F64), 0.05, 0.4)
    ob.fcl_object()
    ob2 = pickle.loads(pickle.dumps(ob))
    P = torch.tensor([[0.75, -0.05, 0.0], [float("nan"), 0.0, 0.0]], dtype=F64)
    for method in ("fcl", "analytic"):
        d, g = signed_distance(P, ob2, method=method)
        assert d[0].item() == pytest.approx(0.10, abs=1e-12)
        assert torch.isnan(d[1]) and torch.isnan(g[1]).all()


def test_link_distances_planar3_and_arm7():
    from robots import load_robot

    p3 = load_robot("planar3")
    # stretched along x; a tall obstacle 0.2 m to the side of link1's middle: D - R - r
    ob = CylinderObstacle([0.15, 0.2, 0.0], radius=0.05, height=0.4)
    d = signed_distance_links(p3, torch.zeros(2, 3, dtype=F64), ob)
    assert d.shape == (2, 3)
    # fcl's cylinder-cylinder distance goes through GJK: ~1e-5 m accurate
    assert d[0, 0].item() == pytest.approx(0.2 - 0.05 - 0.025, abs=5e-5)
    assert torch.all(d[:, 1:] > d[:, :1])
    # obstacle straddling link2: penetration depth of about r + R - offset
    ob_in = CylinderObstacle([0.45, 0.03, 0.0], radius=0.05, height=0.4)
    d_in = signed_distance_links(p3, torch.zeros(3, dtype=F64), ob_in)
    assert d_in.shape == (3,)
    assert d_in[1].item() == pytest.approx(0.03 - 0.05 - 0.025, abs=1e-4)
    # arm7 hanging down: the upper-arm capsule is parallel to a short obstacle beside it
    a7 = load_robot("arm7")
    ob7 = CylinderObstacle([0.2, 0.0, -0.15], radius=0.05, height=0.1)
    d7 = signed_distance_links(a7, torch.zeros(7, dtype=F64), ob7)
    assert d7[0].item() == pytest.approx(0.2 - 0.05 - 0.05, abs=5e-5)
