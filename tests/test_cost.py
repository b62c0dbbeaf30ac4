"""The reaching cost (eq. 14) and its expansions against closed forms and float64 finite differences."""
import functools
import math
from dataclasses import replace

import pytest
import torch

from dgps.config import ConfigError, compose
from dgps.task.cost import ReachingCost, StateLayout
from dgps.dynamics.central_differences import central_jacobian

F64 = torch.float64
PLANAR = StateLayout(3, True)
ARM = StateLayout(7, False)
R_OBS, H_OBS = 0.05, 0.4


@functools.cache
def _paper_cost(planar: bool):
    """The paper's costs, from conf/: planar3's with preset=paper (w4 = 10, unit |g|^2 weights),
    arm7's Lorentzian one."""
    return compose(["task=planar3", "preset=paper"] if planar else ["task=arm7"]).task.cost


def _cost(layout=PLANAR, **kw):
    return ReachingCost(replace(_paper_cost(layout.planar), **kw), layout, R_OBS, H_OBS)


def _points(layout, M, N, T, seed, o_dist=None):
    """Random x [M, N, T, dX], u; o's position at distance o_dist from the cylinder axis if given."""
    g = torch.Generator().manual_seed(seed)
    x = 0.3 * torch.randn(M, N, T, layout.dX, generator=g, dtype=F64)
    u = torch.randn(M, N, T, layout.dU, generator=g, dtype=F64)
    if o_dist is not None:
        op = x[..., layout.o_pos_slice]
        rad = op[..., :2] / op[..., :2].norm(dim=-1, keepdim=True)
        op[..., :2] = rad * o_dist
        if not layout.planar:
            op[..., 2] = 0.1 * torch.randn(op.shape[:-1], generator=g, dtype=F64)  # within the height
    return x, u


def _fd_grad(cost, x, u, final, h=1e-6):
    """Central differences of evaluate w.r.t. z = [x, u] at every point: [..., dZ]."""
    dX = x.shape[-1]
    return central_jacobian(lambda z: cost.evaluate(z[..., :dX], z[..., dX:], final), torch.cat([x, u], -1), h)


def _model(L, l, c, z):
    return 0.5 * torch.einsum("...i,...ij,...j->...", z, L, z) + (l * z).sum(-1) + c


def _where(m, a, b):
    return torch.where(m, torch.tensor(float(a), dtype=F64), torch.tensor(float(b), dtype=F64))


def _final_mask(shape):
    m = torch.zeros(shape, dtype=torch.bool)
    m[..., -1] = True
    return m


@pytest.mark.parametrize("layout,o_dist", [(PLANAR, 0.12), (PLANAR, 0.4), (ARM, 0.15), (ARM, 0.5)])
def test_expansion_value_and_gradient_match_finite_differences(layout, o_dist):
    # o_dist: hinge active (d = o_dist - r < d_safe) or inactive; away from the kink either way
    cost = _cost(layout)
    x, u = _points(layout, 2, 3, 4, seed=1, o_dist=o_dist)
    ex = cost.expand(x, u, per_sample=True)
    z = torch.cat([x, u], -1)
    fin = _final_mask(x.shape[:-1])
    f = cost.evaluate(x, u, fin)
    torch.testing.assert_close(_model(ex.L, ex.l, ex.c, z), f, rtol=1e-10, atol=1e-8)
    grad = (ex.L @ z[..., None])[..., 0] + ex.l
    fd = _fd_grad(cost, x, u, fin)
    scale = fd.abs().amax(-1, keepdim=True).clamp_min(1.0)
    assert ((grad - fd).abs() / scale).max() < 1e-6


def test_smooth_hessian_matches_closed_form_sqrt():
    # sqrt term: w rho'' = w (D/s - (Dg)(Dg)'/s^3), quadratic 2 w5 D, control 2 w7 I
    gw = [1.0, 2.0, 0.5]
    cost = _cost(PLANAR, g_weights=gw, hinge_length=0.0)
    x, u = _points(PLANAR, 1, 2, 3, seed=2, o_dist=0.6)  # hinge inactive
    ex = cost.expand(x, u, per_sample=True)
    D = torch.diag(torch.tensor(gw, dtype=F64))
    g = x[..., PLANAR.g_slice]
    c = cost.config
    fin = _final_mask(x.shape[:-1])
    wr = _where(fin, c.w1, c.w4)
    wq = _where(fin, c.w2, c.w5)
    wu = _where(fin, c.w7_final, c.w7)
    gam = _where(fin, c.gamma1, c.gamma2)
    Dg = g @ D
    s = torch.sqrt(gam + (Dg * g).sum(-1))
    Hg = wr[..., None, None] * (D / s[..., None, None] - Dg[..., :, None] * Dg[..., None, :] / s[..., None, None] ** 3) \
        + 2 * wq[..., None, None] * D
    gs = PLANAR.g_slice
    torch.testing.assert_close(ex.L[..., gs, gs], Hg, rtol=1e-9, atol=1e-9)
    dX = PLANAR.dX
    eye = torch.eye(3, dtype=F64)
    torch.testing.assert_close(ex.L[..., dX:, dX:], 2 * wu[..., None, None] * eye, rtol=0, atol=1e-15)
    # nothing else: q, qd and o do not enter the smooth part, and the hinge is inactive
    mask = torch.ones(PLANAR.dX + PLANAR.dU, PLANAR.dX + PLANAR.dU, dtype=torch.bool)
    mask[gs, gs] = False
    mask[dX:, dX:] = False
    assert ex.L[..., mask].abs().max() == 0


def test_lorentzian_exact_hessian_is_indefinite_and_psd_clips_it():
    x, u = _points(ARM, 1, 2, 3, seed=3, o_dist=0.6)
    exact = _cost(ARM, curvature="exact").expand(x, u, per_sample=True)
    psd = _cost(ARM).expand(x, u, per_sample=True)  # auto -> psd for the Lorentzian
    ev_exact = torch.linalg.eigvalsh(exact.L)
    assert ev_exact.min() < -1.0  # log is concave along g when |g|^2 > gamma
    ev_psd = torch.linalg.eigvalsh(psd.L)
    assert ev_psd.min() > -1e-9 * ev_psd.abs().max()
    # the clipped matrix is the PSD projection: same positive spectrum
    torch.testing.assert_close(ev_psd.clamp_min(0), ev_exact.clamp_min(0), rtol=1e-9, atol=1e-8)
    # gradient and value at the point are unchanged by the projection
    z = torch.cat([x, u], -1)
    g1 = (exact.L @ z[..., None])[..., 0] + exact.l
    g2 = (psd.L @ z[..., None])[..., 0] + psd.l
    torch.testing.assert_close(g1, g2, rtol=1e-9, atol=1e-8)
    torch.testing.assert_close(_model(psd.L, psd.l, psd.c, z), _model(exact.L, exact.l, exact.c, z),
                               rtol=1e-10, atol=1e-8)


@pytest.mark.parametrize("layout", [PLANAR, ARM])
def test_hinge_inactive_far_from_obstacle(layout):
    x, u = _points(layout, 1, 2, 5, seed=4, o_dist=R_OBS + 0.25)
    a = _cost(layout).expand(x, u, per_sample=True)
    b = _cost(layout, w6=0.0, w3=0.0).expand(x, u, per_sample=True)
    for f in ("L", "l", "c"):
        torch.testing.assert_close(getattr(a, f), getattr(b, f), rtol=0, atol=0)
    assert (_cost(layout).distance(x) > _cost(layout).config.d_safe).all()


@pytest.mark.parametrize("layout", [PLANAR, ARM])
def test_hinge_active_pushes_away_from_obstacle(layout):
    cost = _cost(layout)
    x, u = _points(layout, 1, 2, 5, seed=5, o_dist=R_OBS + 0.05)  # d = 0.05 < d_safe
    a = cost.expand(x, u, per_sample=True)
    b = _cost(layout, w6=0.0, w3=0.0).expand(x, u, per_sample=True)
    z = torch.cat([x, u], -1)
    ga = (a.L @ z[..., None])[..., 0] + a.l
    gb = (b.L @ z[..., None])[..., 0] + b.l
    io = layout.o_pos_slice
    op = x[..., io]
    radial = torch.zeros_like(op)
    radial[..., :2] = op[..., :2] / op[..., :2].norm(dim=-1, keepdim=True)
    w = _where(_final_mask(x.shape[:-1]), cost.config.w3, cost.config.w6)
    # hinge gradient = -w * grad d = -w * radial unit vector
    torch.testing.assert_close((ga - gb)[..., io], -w[..., None] * radial, rtol=1e-9, atol=1e-9)
    # moving the EE radially away from the obstacle lowers the cost (smooth part held fixed: w4 etc. 0)
    hinge_only = _cost(layout, w1=0, w2=0, w4=0, w5=0, w7=0)
    x2 = x.clone()
    x2[..., io] = op + 0.01 * radial
    assert (hinge_only.evaluate_trajectory(x2, u) < hinge_only.evaluate_trajectory(x, u)).all()
    assert (((ga - gb)[..., io] * radial).sum(-1) < 0).all()


def test_hinge_curvature_is_psd_rank_one_with_vertex_one_length_further():
    ell = 0.07
    cost = _cost(PLANAR, w1=0, w2=0, w4=0, w5=0, w7=0, hinge_length=ell)
    x, u = _points(PLANAR, 1, 1, 3, seed=6, o_dist=R_OBS + 0.03)
    ex = cost.expand(x, u, per_sample=True)
    ev = torch.linalg.eigvalsh(ex.L)
    w = _where(_final_mask(x.shape[:-1]), cost.config.w3, cost.config.w6)
    assert ev[..., :-1].abs().max() < 1e-6 * w.max()  # rank one
    torch.testing.assert_close(ev[..., -1], w / ell, rtol=1e-12, atol=0)
    # along the outward normal n the model's minimum lies a distance ell further out
    z0 = torch.cat([x, u], -1)
    n = torch.zeros_like(z0)
    op = x[..., PLANAR.o_pos_slice]
    n[..., PLANAR.o_pos_slice] = op / op.norm(dim=-1, keepdim=True)
    ts = torch.linspace(0, 2 * ell, 201, dtype=F64)
    vals = torch.stack([_model(ex.L, ex.l, ex.c, z0 + t * n) for t in ts], -1)
    torch.testing.assert_close(ts[vals.argmin(-1)], torch.full(vals.shape[:-1], ell, dtype=F64),
                               rtol=0, atol=1.5e-3)
    # hinge_length 0: no curvature at all
    ex0 = _cost(PLANAR, w1=0, w2=0, w4=0, w5=0, w7=0, hinge_length=0.0).expand(x, u, per_sample=True)
    assert ex0.L.abs().max() == 0


@pytest.mark.parametrize("layout", [PLANAR, ARM])
def test_expansion_is_psd_everywhere(layout):
    cost = _cost(layout)
    x, u = _points(layout, 2, 3, 20, seed=7)
    x[..., layout.o_pos_slice] *= 0.5  # many points inside d_safe
    L = cost.expand(x, u, per_sample=True).L
    ev = torch.linalg.eigvalsh(L)
    assert (ev.min(-1).values >= -1e-8 * ev.abs().max(-1).values).all()


def test_mean_expansion_is_mean_of_sample_models():
    cost = _cost(PLANAR)
    x, u = _points(PLANAR, 2, 4, 6, seed=8)
    per = cost.expand(x, u, per_sample=True)
    qc = cost.expand(x, u)
    from dgps.lqg import QuadraticCost

    assert isinstance(qc, QuadraticCost)
    assert tuple(qc.L.shape) == (2, 6, 15, 15) and tuple(qc.l.shape) == (2, 6, 15) and tuple(qc.c.shape) == (2, 6)
    torch.testing.assert_close(qc.L, per.L.mean(1))
    # the mean model at any z is the mean of the sample models at z
    z = torch.randn(2, 6, 15, dtype=F64)
    torch.testing.assert_close(_model(qc.L, qc.l, qc.c, z), _model(per.L, per.l, per.c, z[:, None]).mean(1))


def test_evaluate_closed_form_and_final_step():
    cost = _cost(PLANAR)
    c = cost.config
    x = torch.zeros(2, 12, dtype=F64)
    x[:, 6:9] = torch.tensor([0.3, -0.4, 0.0], dtype=F64)  # |g| = 0.5
    x[:, 9:11] = torch.tensor([0.1, 0.0], dtype=F64)  # d = 0.1 - 0.05 = 0.05
    u = torch.full((2, 3), 2.0, dtype=F64)
    stage = c.w4 * math.sqrt(c.gamma2 + 0.25) + c.w5 * 0.25 + c.w6 * (c.d_safe - 0.05) + c.w7 * 12
    final = c.w1 * math.sqrt(c.gamma1 + 0.25) + c.w2 * 0.25 + c.w3 * (c.d_safe - 0.05)
    l = cost.evaluate_trajectory(x, u)
    torch.testing.assert_close(l, torch.tensor([stage, final], dtype=F64), rtol=1e-13, atol=0)
    torch.testing.assert_close(cost.total(x, u), torch.tensor(stage + final, dtype=F64), rtol=1e-13, atol=0)
    torch.testing.assert_close(cost.safe_distance_cost(x), torch.tensor(0.2, dtype=F64), rtol=1e-13, atol=0)
    lor = _cost(ARM)
    cl = lor.config
    xa = torch.zeros(26, dtype=F64)
    xa[14] = 0.5
    xa[20] = 1.0  # far from the obstacle
    ua = torch.zeros(7, dtype=F64)
    want = cl.w4 * math.log(cl.gamma2 + 0.25) + cl.w5 * 0.25
    torch.testing.assert_close(lor.evaluate(xa, ua), torch.tensor(want, dtype=F64), rtol=1e-13, atol=0)
    # optional final control cost
    x2 = torch.zeros(1, 12, dtype=F64)
    x2[0, 9] = 1.0
    u2 = torch.ones(1, 3, dtype=F64)
    d = _cost(PLANAR, w7_final=0.5).evaluate_trajectory(x2, u2) - cost.evaluate_trajectory(x2, u2)
    torch.testing.assert_close(d, torch.tensor([1.5], dtype=F64))


def _arm_x(p):
    """States of the arm layout whose o position is p [K, 3]."""
    x = torch.zeros(p.shape[0], ARM.dX, dtype=F64)
    x[:, ARM.o_pos_slice] = p
    return x


def test_distance_closed_forms_and_gradient():
    cost = _cost(ARM)  # R_OBS = 0.05, H_OBS = 0.4
    p = torch.tensor([[0.3, 0.4, 0.0],  # radial: 0.5 - 0.05
                      [0.0, 0.01, 0.5],  # axial: 0.5 - 0.2
                      [0.3, 0.4, 0.5],  # rim: hypot(0.45, 0.3)
                      [0.01, 0.0, 0.0],  # inside: max(0.01 - 0.05, -0.2)
                      [0.0, 0.03, 0.19]], dtype=F64)  # inside near a cap: max(-0.02, -0.01)
    d, g = cost.distance_and_gradient(_arm_x(p))
    want = torch.tensor([0.45, 0.3, math.hypot(0.45, 0.3), -0.04, -0.01], dtype=F64)
    torch.testing.assert_close(d, want, rtol=1e-13, atol=1e-15)
    torch.testing.assert_close(g.norm(dim=-1), torch.ones(5, dtype=F64))
    fd = central_jacobian(lambda pv: cost.distance(_arm_x(pv)), p, 1e-7)
    for k in range(3):
        torch.testing.assert_close(g[:, k], fd[:, k], rtol=0, atol=1e-6)
    # planar: the EE point lies in the cylinder's mid-plane, d = |o_xy| - r
    xp = torch.zeros(3, 12, dtype=F64)
    xp[:, 9:11] = torch.tensor([[0.3, 0.4], [0.0, 0.02], [-0.1, 0.0]], dtype=F64)
    dp, gp = _cost(PLANAR).distance_and_gradient(xp)
    torch.testing.assert_close(dp, torch.tensor([0.45, -0.03, 0.05], dtype=F64), rtol=1e-13, atol=1e-15)
    torch.testing.assert_close(gp, torch.tensor([[0.6, 0.8], [0.0, 1.0], [-1.0, 0.0]], dtype=F64))


def test_fcl_backend_matches_analytic():
    g = torch.Generator().manual_seed(9)
    p = torch.randn(300, 3, generator=g, dtype=F64) * torch.tensor([0.06, 0.06, 0.25], dtype=F64)
    a, fcl = _cost(ARM), _cost(ARM, distance="fcl")
    da, ga = a.distance_and_gradient(_arm_x(p))
    df, gf = fcl.distance_and_gradient(_arm_x(p))
    assert (da < 0).sum() > 20 and (da > 0).sum() > 20  # both sides of the surface are exercised
    torch.testing.assert_close(df, da, rtol=0, atol=1e-5)
    out = da > 0
    torch.testing.assert_close(gf[out], ga[out], rtol=0, atol=1e-6)
    # inside, fcl's EPA nearest point is good to ~1e-6 m, so its direction (p - s)/d is rougher
    torch.testing.assert_close(gf[~out], ga[~out], rtol=0, atol=2e-2)
    # the cost itself through either backend
    x, u = _points(PLANAR, 1, 2, 10, seed=10, o_dist=0.12)
    torch.testing.assert_close(_cost(PLANAR, distance="fcl").evaluate_trajectory(x, u),
                               _cost(PLANAR).evaluate_trajectory(x, u), rtol=1e-12, atol=1e-6)


def test_bad_input_raises_value_error():
    cost = _cost(PLANAR)
    x, u = _points(PLANAR, 1, 1, 2, seed=11)
    with pytest.raises(ValueError, match="x"):
        cost.expand(x[..., :5], u)
    with pytest.raises(ValueError, match="u"):
        cost.expand(x, u[..., :2])
    with pytest.raises(ValueError, match="x"):
        cost.expand(x[0], u[0])
    bad = x.clone()
    bad[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        cost.evaluate(bad, u)
    # the cost's settings are checked by the one validator (dgps.config), naming the field
    with pytest.raises(ConfigError, match="task.cost.kind"):
        compose(["task.cost.kind=huber"])
    with pytest.raises(ConfigError, match="task.cost.w6"):
        compose(["task.cost.w6=-1.0"])
    with pytest.raises(ConfigError, match=r"task.cost.g_weights = \[1.0, 1.0\]: expected 3 values"):
        compose(["task.cost.g_weights=[1.0,1.0]"])
    with pytest.raises(ConfigError, match=r"task.cost.w8: Key 'w8' not in 'CostConfig'"):
        compose(["+task.cost.w8=1.0"])
    c = compose(["task.cost.w6=3.0", "task.cost.kind=lorentzian"]).task.cost
    assert c.w6 == 3.0 and c.kind == "lorentzian"


@pytest.mark.slow
def test_expansion_at_paper_size_runs():
    # timing is reported by `python -m bench.cost`; this only checks the full-size call works
    cost = _cost(PLANAR)
    x, u = _points(PLANAR, 4, 6, 500, seed=12)
    qc = cost.expand(x, u)
    assert tuple(qc.L.shape) == (4, 500, 15, 15)


@pytest.mark.parametrize("layout,kind", [(PLANAR, "sqrt"), (PLANAR, "lorentzian"), (ARM, "sqrt"), (ARM, "lorentzian")])
def test_majorized_model_is_tangent_upper_bound_with_minimum_at_target(layout, kind):
    # target term only (no hinge, no control): the model around every sample point must equal the
    # cost and its gradient there, lie above the cost everywhere in g, and be lowest at g = 0
    kw = dict(kind=kind, w3=0.0, w6=0.0, w7=0.0, curvature="majorize", gamma1=1e-4, gamma2=1e-4)
    cost = _cost(layout, **kw)
    exact = _cost(layout, **{**kw, "curvature": "exact"})
    x, u = _points(layout, 1, 3, 4, seed=9)
    ex = cost.expand(x, u, per_sample=True)
    ref = exact.expand(x, u, per_sample=True)
    z0 = torch.cat([x, u], -1)
    fin = _final_mask(x.shape[:-1])
    torch.testing.assert_close(_model(ex.L, ex.l, ex.c, z0), cost.evaluate(x, u, fin), rtol=1e-12, atol=1e-9)
    grad = (ex.L @ z0[..., None])[..., 0] + ex.l
    grad_ref = (ref.L @ z0[..., None])[..., 0] + ref.l
    torch.testing.assert_close(grad, grad_ref, rtol=1e-10, atol=1e-8)
    assert torch.linalg.eigvalsh(ex.L).min() >= 0
    gs = layout.g_slice
    gen = torch.Generator().manual_seed(10)
    for scale in (0.01, 0.3, 3.0):  # random g near and far from the expansion point
        x2 = x.clone()
        x2[..., gs] = x[..., gs] + scale * torch.randn(x[..., gs].shape, generator=gen, dtype=F64)
        z2 = torch.cat([x2, u], -1)
        assert (_model(ex.L, ex.l, ex.c, z2) >= cost.evaluate(x2, u, fin) - 1e-9).all()
    # the model's minimizer in g (everything else held) is the target g = 0 ...
    Lg, lg = ex.L[..., gs, gs], (ex.L[..., gs, :] @ z0[..., None])[..., 0] - (ex.L[..., gs, gs] @ x[..., gs, None])[..., 0] + ex.l[..., gs]
    g_star = -torch.linalg.solve(Lg, lg)
    torch.testing.assert_close(g_star, torch.zeros_like(g_star), rtol=0, atol=1e-10)
    # ... while the exact Hessian's lies beyond it: with almost no curvature along g0 itself, the
    # model's minimum is about w_rho / (2 w_quad) past the target (planar3: 1e4 / 100 = 100 m at
    # the final step; arm7's larger quadratic weight: 0.5 m)
    Lr = ref.L[..., gs, gs] + 1e-12 * torch.eye(gs.stop - gs.start, dtype=F64)
    lr = (ref.L[..., gs, :] @ z0[..., None])[..., 0] - (ref.L[..., gs, gs] @ x[..., gs, None])[..., 0] + ref.l[..., gs]
    if kind == "sqrt" and layout.planar:
        assert (torch.linalg.solve(Lr, -lr).norm(dim=-1) > 3 * x[..., gs].norm(dim=-1)).any()


def _checksum(t: torch.Tensor) -> float:
    """A fixed linear functional of every entry: sum_i cos(i) t_i (one number that any change moves)."""
    f = t.flatten()
    return float((f * torch.cos(torch.arange(f.numel(), dtype=F64))).sum())


def test_default_planar3_cost_is_unchanged():
    # stored from the code before target_kind/safe_kind existed (git fa47c4e, conf/task/planar3.yaml's
    # cost, no preset): the default kinds (rho, signed_distance, no value quirk) must reproduce it
    cost = ReachingCost(compose(["task=planar3"]).task.cost, PLANAR, R_OBS, H_OBS)
    g = torch.Generator().manual_seed(20260)
    x = 0.3 * torch.randn(2, 2, 5, PLANAR.dX, generator=g, dtype=F64)
    u = torch.randn(2, 2, 5, PLANAR.dU, generator=g, dtype=F64)
    x[..., PLANAR.o_pos_slice] *= 0.5  # some points inside the hinge
    traj = [423.3027728725406, 158.68682694938272, 1065.7225934330784, 940.5855908094015, 8149.752496988525,
            941.1417967047881, 595.5026920036718, 161.65673515232282, 214.9998626035472, 109745.27089257196,
            471.4808971930558, 416.5077421283748, 481.5010401068626, 693.1306252509817, 160035.66721587564,
            233.95078407227555, 1058.0827853446617, 244.861987035513, 270.1989429129658, 5711.1589550434355]
    safe = [0.1615967106963403, 0.17854646193488688, 0.14086791484362932, 0.16981636787707177]
    c = [566.4311039015466, 9.452656139784524e-07, 521.8510454341612, 540.5657948434392, 1.8480153300970414e-06,
         436.80280431256136, 2.518957341984946e-07, 9.278995452250071e-07, 6.976824161525047e-07, 544362.0079131383,
         643.4074837136275, 617.8486187409369, 3.1153339167113724e-07, 579.0124866723424, 501548.6907184694,
         6.411679577071798e-07, 503.0664132394876, 585.0653313110613, 529.2385099221389, 2.6339169032496557e-06]
    tight = dict(rtol=1e-13, atol=1e-18)
    torch.testing.assert_close(cost.evaluate_trajectory(x, u).flatten(), torch.tensor(traj, dtype=F64), **tight)
    torch.testing.assert_close(cost.safe_distance_cost(x).flatten(), torch.tensor(safe, dtype=F64), **tight)
    e = cost.expand(x, u, per_sample=True)
    torch.testing.assert_close(e.c.flatten(), torch.tensor(c, dtype=F64), rtol=1e-13, atol=1e-12)
    q = cost.expand(x, u)
    for got, ref in ((_checksum(e.L), 9933483.107862044), (_checksum(e.l), 1213466.0127718523),
                     (_checksum(q.L), 5780937.725243704), (_checksum(q.l), 1625523.5480486003),
                     (_checksum(q.c), -405502.71073890565)):
        assert abs(got - ref) <= 1e-12 * abs(ref), (got, ref)
