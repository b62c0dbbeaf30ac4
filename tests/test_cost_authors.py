"""The authors' cost kinds (target_kind l1l2, safe_kind per_axis, the value quirk) against closed
forms from docs/authors_scenario.md 2.1-2.2 and float64 finite differences."""
import functools
import math
from dataclasses import replace

import pytest
import torch

from dgps.config import ConfigError, compose
from dgps.dynamics.central_differences import central_jacobian
from dgps.task.cost import ReachingCost, StateLayout

F64 = torch.float64
PLANAR = StateLayout(3, True)
ARM = StateLayout(7, False)
R_OBS, H_OBS = 0.05, 0.1
S = math.sqrt(0.15 ** 2 / 2)  # the authors' per-axis band half-width


@functools.cache
def _authors_cfg():
    return compose(["task=planar3_authors"]).task.cost


def _cost(layout=PLANAR, **kw):
    return ReachingCost(replace(_authors_cfg(), **kw), layout, R_OBS, H_OBS)


def _points(layout, M, N, T, seed, o_far=False):
    """x [M, N, T, dX], u: g of order 0.1-0.3; o's x, y inside a band but >= 0.01 from its edges and
    from 0 (away from the hinge's kinks), or outside both bands (o_far)."""
    gen = torch.Generator().manual_seed(seed)
    x = 0.2 * torch.randn(M, N, T, layout.dX, generator=gen, dtype=F64)
    u = torch.randn(M, N, T, layout.dU, generator=gen, dtype=F64)
    op = x[..., layout.o_pos_slice]
    mag = torch.rand(op.shape, generator=gen, dtype=F64)
    sign = torch.where(torch.rand(op.shape, generator=gen) < 0.5, -1.0, 1.0).to(F64)
    if o_far:
        op[...] = sign * (S + 0.05 + 0.3 * mag)
    else:
        op[...] = sign * (0.01 + (S - 0.02) * mag)
    return x, u


def _final_mask(shape):
    m = torch.zeros(shape, dtype=torch.bool)
    m[..., -1] = True
    return m


def _model(L, l, c, z):
    return 0.5 * torch.einsum("...i,...ij,...j->...", z, L, z) + (l * z).sum(-1) + c


def _grad(ex, z):
    return (ex.L @ z[..., None])[..., 0] + ex.l


def _fd_grad(cost, x, u, fin, h=1e-6):
    dX = x.shape[-1]
    return central_jacobian(lambda z: cost.evaluate(z[..., :dX], z[..., dX:], fin), torch.cat([x, u], -1), h)


def _authors_target_cost(g, final):
    """docs/authors_scenario.md 2.1, written out: 100 sqrt(1e-12 + gx^2 + gy^2 + 1e-4 gyaw^2)
    + 0.25 (gx^2 + gy^2) + 0.0025 gyaw^2 per stage step, 1001 x the same at T-1; plus the final
    term's 1e3 x 10 sqrt(1e-10) at t < T-1 (its zero-weighted root)."""
    gx, gy, gyaw = g
    e = 100 * math.sqrt(1e-12 + gx ** 2 + gy ** 2 + 1e-4 * gyaw ** 2) + 0.25 * (gx ** 2 + gy ** 2) + 0.0025 * gyaw ** 2
    return 1001 * e if final else e + 1e3 * 10 * math.sqrt(1e-10)


def test_authors_task_composes_with_their_values():
    c = _authors_cfg()
    assert (c.target_kind, c.safe_kind, c.safe_value_every_step) == ("l1l2", "per_axis", True)
    assert (c.l1, c.l2, c.l1l2_alpha, list(c.l1l2_weights)) == (10.0, 0.05, 1e-10, [10.0, 10.0, 0.1])
    assert (c.l1l2_stage_weight, c.l1l2_final_weight, c.w6, c.w3) == (1.0, 1e3, 2e3, 2e3 + 2e6)
    assert c.per_axis_distance == pytest.approx(S, rel=1e-15) and c.per_axis_slope == 1.0
    assert c.w7 == c.w7_final == 0.5e-6  # 0.5 x 1e-6 |u|^2 at every step
    t = compose(["task=planar3_authors"]).task
    assert (t.policy.hidden, t.policy.batch_size, t.policy.lr, t.init.variance, t.noise_smooth_sigma) == \
        ([40, 40], 64, 1e-5, 1.0, 5.0)
    assert t.sample_action == "commanded" and (t.dt, t.substeps) == (0.03, 30)
    p3 = compose(["task=planar3"]).task
    assert [asdict_c(a) for a in t.train + t.test] == [asdict_c(a) for a in p3.train + p3.test]


def asdict_c(c):
    return (list(c.q0), list(c.target), list(c.obstacle))


@pytest.mark.parametrize("final", [False, True])
def test_l1l2_value_matches_the_written_out_cost(final):
    cost = _cost(w6=0.0, w3=0.0, w7=0.0, w7_final=0.0)
    x, u = _points(PLANAR, 1, 1, 6, seed=1)
    x = x[0, 0]
    got = cost.evaluate(x, u[0, 0], final)
    gs = PLANAR.g_slice
    ref = torch.tensor([_authors_target_cost(g.tolist(), final) for g in x[:, gs]], dtype=F64)
    torch.testing.assert_close(got, ref, rtol=1e-13, atol=0)
    # at the target: l1 sqrt(alpha) times the step's weight (1, 1001 at T-1), plus the constant before T-1
    x0 = x.clone()
    x0[:, gs] = 0.0
    ref0 = 1001 * 10 * 1e-5 if final else 10 * 1e-5 + 1e3 * 10 * 1e-5
    torch.testing.assert_close(cost.evaluate(x0, u[0, 0], final), torch.full((6,), ref0, dtype=F64), rtol=1e-14, atol=0)


def test_l1l2_equals_the_rho_form_where_yaw_is_zero():
    # planar3_authors' rho fields are the l1l2 term rewritten (exact in position): an independent path
    x, u = _points(PLANAR, 1, 2, 5, seed=2)
    x[..., PLANAR.g_slice.stop - 1] = 0.0
    l1l2 = _cost().evaluate_trajectory(x, u)
    rho = _cost(target_kind="rho").evaluate_trajectory(x, u)
    const = torch.where(_final_mask(x.shape[:-1]), 0.0, 1e3 * 10 * 1e-5).to(F64)
    torch.testing.assert_close(l1l2, rho + const, rtol=1e-12, atol=0)


@pytest.mark.parametrize("layout", [PLANAR, ARM])
@pytest.mark.parametrize("quirk", [False, True])
def test_expansion_matches_finite_differences(layout, quirk):
    cost = _cost(layout, curvature="exact", safe_value_every_step=quirk,
                 l1l2_weights=None if not layout.planar else [10.0, 10.0, 0.1])
    x, u = _points(layout, 2, 2, 4, seed=3)
    ex = cost.expand(x, u, per_sample=True)
    z = torch.cat([x, u], -1)
    fin = _final_mask(x.shape[:-1])
    torch.testing.assert_close(_model(ex.L, ex.l, ex.c, z), cost.evaluate(x, u, fin), rtol=1e-11, atol=1e-9)
    fd = _fd_grad(cost, x, u, fin)
    grad = _grad(ex, z)
    o = layout.o_pos_slice
    if quirk:
        # the value weighs the hinge w3 at every step, the gradient w6 before T-1: the o part of
        # the value's derivative is w3 / w6 times the expansion's there, equal at T-1
        ratio = torch.where(fin, 1.0, cost.config.w3 / cost.config.w6).to(F64)
        fd[..., o] = fd[..., o] / ratio[..., None]
    scale = fd.abs().amax(-1, keepdim=True).clamp_min(1.0)
    assert ((grad - fd).abs() / scale).max() < 1e-7
    # the hinge's slope: w6 (w3 at T-1) per axis, towards larger |o_i|, x and y only
    w = torch.where(fin, cost.config.w3, cost.config.w6).to(F64)
    oo = x[..., o]
    ref_o = -w[..., None] * torch.sign(oo)
    if not layout.planar:
        ref_o[..., 2] = 0.0
    torch.testing.assert_close(grad[..., o], ref_o, rtol=1e-14, atol=0)


def test_l1l2_hessian_matches_closed_form_and_second_differences():
    # authors_scenario.md 2.1: l1 (diag(wp^2)/s - (wp^2 g)(wp^2 g)'/s^3) + l2 diag(wp), times the weight
    cost = _cost(curvature="exact")
    x, u = _points(PLANAR, 1, 2, 3, seed=4)
    ex = cost.expand(x, u, per_sample=True)
    gs = PLANAR.g_slice
    g = x[..., gs]
    wp = torch.tensor([10.0, 10.0, 0.1], dtype=F64)
    s = torch.sqrt(1e-10 + ((wp * g) ** 2).sum(-1))[..., None, None]
    a = wp * wp * g
    H = 10 * (torch.diag(wp * wp) / s - a[..., :, None] * a[..., None, :] / s ** 3) + 0.05 * torch.diag(wp)
    wt = torch.where(_final_mask(x.shape[:-1]), 1001.0, 1.0).to(F64)[..., None, None]
    torch.testing.assert_close(ex.L[..., gs, gs], wt * H, rtol=1e-10, atol=0)
    assert torch.linalg.eigvalsh(ex.L[..., gs, gs]).min() > 0  # convex: exact is PSD ("auto" keeps it)
    # float64 second differences of the value itself, g block
    fin = _final_mask(x.shape[:-1])
    dX = PLANAR.dX

    target_only = _cost(curvature="exact", w3=0.0, w6=0.0, w7=0.0, w7_final=0.0)  # small values: little round-off

    def grad_fd(zz):
        return central_jacobian(lambda z: target_only.evaluate(z[..., :dX], z[..., dX:], fin), zz, 1e-6)

    H_fd = central_jacobian(grad_fd, torch.cat([x, u], -1), 1e-5)[..., gs, gs]
    Hg = ex.L[..., gs, gs]
    # nested differences: round-off ~1e-16 |l| / (1e-6 1e-5) and truncation ~1e-8 times the fourth
    # derivative, relative to each point's largest entry
    assert ((H_fd - Hg).abs().amax((-2, -1)) / Hg.abs().amax((-2, -1))).max() < 1e-5
    # auto == exact for l1l2, and the hinge adds no curvature at all
    torch.testing.assert_close(_cost().expand(x, u, per_sample=True).L, ex.L, rtol=0, atol=0)
    o = PLANAR.o_pos_slice
    assert ex.L[..., o, :].abs().max() == 0 and ex.L[..., :, o].abs().max() == 0


def test_l1l2_majorizer_is_tangent_upper_bound_with_minimum_at_target():
    kw = dict(w3=0.0, w6=0.0, w7=0.0, w7_final=0.0)
    cost = _cost(curvature="majorize", **kw)
    exact = _cost(curvature="exact", **kw)
    x, u = _points(PLANAR, 1, 3, 4, seed=5)
    ex = cost.expand(x, u, per_sample=True)
    z0 = torch.cat([x, u], -1)
    fin = _final_mask(x.shape[:-1])
    torch.testing.assert_close(_model(ex.L, ex.l, ex.c, z0), cost.evaluate(x, u, fin), rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(_grad(ex, z0), _grad(exact.expand(x, u, per_sample=True), z0), rtol=1e-10, atol=1e-8)
    gs = PLANAR.g_slice
    gen = torch.Generator().manual_seed(6)
    for scale in (0.01, 0.3, 3.0):
        x2 = x.clone()
        x2[..., gs] += scale * torch.randn(x[..., gs].shape, generator=gen, dtype=F64)
        assert (_model(ex.L, ex.l, ex.c, torch.cat([x2, u], -1)) >= cost.evaluate(x2, u, fin) - 1e-9).all()
    Lg = ex.L[..., gs, gs]
    lg = ex.l[..., gs]  # q, qd, o, u do not couple to g
    torch.testing.assert_close(-torch.linalg.solve(Lg, lg), torch.zeros_like(lg), rtol=0, atol=1e-10)


def test_per_axis_hinge_closed_form_whatever_the_safe_kind():
    # o = ee - obstacle centre; h = sum_{x, y} max(0, s - |o_i|), unweighted (no slope, no w)
    pts = [((0.05, 0.2), S - 0.05), ((0.0, 0.0), 2 * S), ((0.2, -0.03), S - 0.03), ((-0.04, 0.06), 2 * S - 0.1),
           ((0.3, -0.5), 0.0)]
    for cfg in (["task=planar3"], ["task=planar3_authors", "task.cost.per_axis_slope=7.0"]):
        cost = ReachingCost(compose(cfg).task.cost, PLANAR, R_OBS, H_OBS)
        x = torch.zeros(len(pts), PLANAR.dX, dtype=F64)
        x[:, PLANAR.o_pos_slice] = torch.tensor([p for p, _ in pts], dtype=F64)
        torch.testing.assert_close(cost.per_axis_hinge(x), torch.tensor([h for _, h in pts], dtype=F64),
                                   rtol=1e-14, atol=1e-16)
    # trajectories [..., T, dX] -> [..., T]
    xt, _ = _points(PLANAR, 2, 3, 7, seed=7)
    assert cost.per_axis_hinge(xt).shape == (2, 3, 7)


@pytest.mark.parametrize("quirk", [False, True])
def test_value_quirk_adds_the_final_weight_at_every_step(quirk):
    x, u = _points(PLANAR, 2, 3, 6, seed=8)
    cost = _cost(safe_value_every_step=quirk, per_axis_slope=1.0)
    no_safe = _cost(w3=0.0, w6=0.0)
    h = cost.per_axis_hinge(x)  # [2, 3, 6]
    assert (h > 0).all()
    fin = _final_mask(h.shape)
    c = cost.config
    w_val = torch.full_like(h, c.w3) if quirk else torch.where(fin, c.w3, c.w6).to(F64)
    per_step = cost.evaluate_trajectory(x, u) - no_safe.evaluate_trajectory(x, u)
    torch.testing.assert_close(per_step, w_val * h, rtol=1e-9, atol=1e-6)
    torch.testing.assert_close(cost.safe_cost_per_step(x), w_val * h, rtol=1e-14, atol=0)
    # the sample's total (its ranking) carries (2e3 + 2e6) h_t at every step under the quirk
    torch.testing.assert_close(cost.total(x, u) - no_safe.total(x, u), (w_val * h).sum(-1), rtol=1e-9, atol=1e-5)
    # the paper's metric stays unweighted: sum_t h_t (m)
    torch.testing.assert_close(cost.safe_distance_cost(x), h.sum(-1), rtol=1e-14, atol=0)
    # the expansion: c carries the value, the gradient only w6 before T-1 (w3 at T-1)
    ex, ex0 = cost.expand(x, u, per_sample=True), no_safe.expand(x, u, per_sample=True)
    z = torch.cat([x, u], -1)
    torch.testing.assert_close(_model(ex.L, ex.l, ex.c, z) - _model(ex0.L, ex0.l, ex0.c, z), w_val * h,
                               rtol=1e-9, atol=1e-6)
    o = PLANAR.o_pos_slice
    w_grad = torch.where(fin, c.w3, c.w6).to(F64)
    torch.testing.assert_close(ex.l[..., o], -w_grad[..., None] * torch.sign(x[..., o]), rtol=1e-14, atol=0)
    # the mean expansion (what the LQG and the Laplace costs get) too
    q = cost.expand(x, u)
    torch.testing.assert_close(q.c, ex.c.mean(1), rtol=1e-12, atol=1e-9)


def test_quirk_applies_to_the_signed_distance_kind_too():
    base = dict(safe_kind="signed_distance", target_kind="rho")
    x, u = _points(PLANAR, 1, 2, 5, seed=9)
    off, on = _cost(**base, safe_value_every_step=False), _cost(**base, safe_value_every_step=True)
    hinge = torch.clamp(off.config.d_safe - off.distance(x), min=0.0)
    assert (hinge > 0).any()
    fin = _final_mask(hinge.shape)
    diff = on.evaluate_trajectory(x, u) - off.evaluate_trajectory(x, u)
    torch.testing.assert_close(diff, torch.where(fin, 0.0, on.config.w3 - on.config.w6).to(F64) * hinge,
                               rtol=1e-9, atol=1e-6)
    a, b = off.expand(x, u, per_sample=True), on.expand(x, u, per_sample=True)
    torch.testing.assert_close(a.l, b.l, rtol=0, atol=0)
    torch.testing.assert_close(a.L, b.L, rtol=0, atol=0)


def test_hinge_inactive_outside_both_bands():
    x, u = _points(PLANAR, 1, 2, 5, seed=10, o_far=True)
    a = _cost().expand(x, u, per_sample=True)
    b = _cost(w6=0.0, w3=0.0).expand(x, u, per_sample=True)
    for f in ("L", "l", "c"):
        torch.testing.assert_close(getattr(a, f), getattr(b, f), rtol=0, atol=0)


@pytest.mark.parametrize("override,field", [
    ("task.cost.target_kind=l2", "task.cost.target_kind"),
    ("task.cost.safe_kind=disc", "task.cost.safe_kind"),
    ("task.cost.l1=-1.0", "task.cost.l1"),
    ("task.cost.l2=-0.1", "task.cost.l2"),
    ("task.cost.l1l2_alpha=0.0", "task.cost.l1l2_alpha"),
    ("task.cost.l1l2_weights=[1.0,1.0]", "task.cost.l1l2_weights"),
    ("task.cost.l1l2_weights=[1.0,-1.0,1.0]", "task.cost.l1l2_weights"),
    ("task.cost.l1l2_stage_weight=-1.0", "task.cost.l1l2_stage_weight"),
    ("task.cost.l1l2_final_weight=nan", "task.cost.l1l2_final_weight"),
    ("task.cost.per_axis_distance=0.0", "task.cost.per_axis_distance"),
    ("task.cost.per_axis_slope=-1.0", "task.cost.per_axis_slope"),
    ("task.cost.safe_value_every_step=sometimes", "task.cost.safe_value_every_step"),
])
@pytest.mark.parametrize("task", ["planar3", "planar3_authors"])
def test_bad_values_are_refused_naming_the_field(task, override, field):
    with pytest.raises(ConfigError) as e:
        compose([f"task={task}", override])
    msg = str(e.value)
    assert field in msg and "\n" not in msg
