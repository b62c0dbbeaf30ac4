"""Analytic dynamics: F_t equals central finite differences of the full state map (float64)."""
import pytest
import torch

from dgps.tools.compare_linearization import compare, one_step_error
from dgps.dynamics.analytic import AnalyticDynamics
from dgps.algo.components import build
from dgps.algo.mdgps import initial_state
from dgps.task.sampling import sample_local
from dgps.dynamics.central_differences import central_jacobian
from tests.loop_helpers import small_config


def _full_map(comp, x, u, cond):
    """x_{t+1} = phi(step(s(x_t), u_t)) for one state."""
    n = comp.robot.n_joints
    q, qd = comp.sim.step(x[None, :n], x[None, n:2 * n], u[None])
    return comp.task.state(q, qd, torch.tensor([cond]))[0]


def _check(task_name):
    comp = build(small_config(f"task={task_name}", "horizon=6", "samples=2"))
    samples, _ = sample_local(comp, initial_state(comp).local, 0)
    an = AnalyticDynamics(comp.sim, lambda q, qd, c: comp.task.state_jacobian(q, qd, c), comp.robot.n_joints,
                          comp.train_ids)
    Fx, Fu = an.jacobians(samples)
    n, dX = comp.robot.n_joints, comp.task.dX
    h = 1e-6
    for m, j, t in [(0, 0, 0), (1, 1, 3), (comp.task.n_train - 1, 0, 4)]:
        x, u = samples.x[m, j, t].clone(), samples.u[m, j, t].clone()
        lim = comp.sim.torque_limit.cpu()
        u = u.clamp(-0.8 * lim, 0.8 * lim)  # stay off the clipping kink for the finite differences
        an_c = AnalyticDynamics(comp.sim, lambda q, qd, c: comp.task.state_jacobian(q, qd, torch.full_like(c, m)),
                                n, torch.tensor([m]))
        Fx_s, Fu_s = an_c.jacobians(type(samples)(x[None, None, None].expand(1, 1, 2, dX).clone(),
                                                  u[None, None, None].expand(1, 1, 2, -1).clone(),
                                                  torch.zeros(1, 1, 2)))
        fd_x = torch.zeros(dX, dX, dtype=torch.float64)  # the task-state columns: x' depends on s only
        fd_x[:, : 2 * n] = central_jacobian(lambda s: _full_map(comp, torch.cat([s, x[2 * n:]]), u, m), x[: 2 * n], h)
        fd_u = central_jacobian(lambda uv: _full_map(comp, x, uv, m), u, h)
        scale = fd_x.abs().max()
        assert (Fx_s[0, 0, 0] - fd_x).abs().max() < 1e-6 * scale, task_name
        assert (Fu_s[0, 0, 0] - fd_u).abs().max() < 1e-6 * fd_u.abs().max(), task_name
        assert torch.equal(Fx_s[0, 0, 0, :, 2 * n:], torch.zeros(dX, dX - 2 * n, dtype=torch.float64))
    assert Fx.shape == (comp.task.n_train, 2, 5, dX, dX)


def test_analytic_F_equals_finite_differences_planar3():
    _check("planar3")


@pytest.mark.slow  # arm7's forward-mode linearization module: ~4 minutes to compile on a cold cache
def test_analytic_F_equals_finite_differences_arm7():
    _check("arm7")


def test_analytic_update_well_formed_and_predicts():
    comp = build(small_config("horizon=20", "samples=3", "dynamics=analytic"))
    samples, _ = sample_local(comp, initial_state(comp).local, 0)
    dyn = comp.dynamics_model.update(samples)
    assert dyn.F.shape == (4, 20, 12, 15)
    assert torch.isfinite(dyn.F).all() and torch.isfinite(dyn.f).all()
    assert (torch.linalg.eigvalsh(dyn.cov) > 0).all()
    # the model passes through the sample means and predicts held-out samples better than "no change"
    held, _ = sample_local(comp, initial_state(comp).local, 5)
    err = one_step_error(dyn, held)
    still = (held.x[:, :, 1:] - held.x[:, :, :-1]).norm(dim=-1).mean((0, 1))
    assert err.mean() < still.mean()


def test_compare_tool_reports_finite_errors():
    res = compare(small_config("horizon=15", "samples=3"))
    for k in ("rel_F_error", "pred_error_fitted", "pred_error_analytic", "rel_F_error_numdiff", "pred_error_numdiff"):
        assert res[k].shape == (14,) and (res[k] >= 0).all() and torch.isfinite(torch.as_tensor(res[k])).all()


def test_delta_task_rows_equal_finite_differences_of_the_increment_map():
    """task_rows="delta": task rows linearize x_task + phi(step(s, u)) - phi(s); state rows unchanged."""
    comp = build(small_config("horizon=6", "samples=2"))
    samples, _ = sample_local(comp, initial_state(comp).local, 0)
    n, dX, m = comp.robot.n_joints, comp.task.dX, 1
    x, u = samples.x[m, 0, 2].clone(), samples.u[m, 0, 2].clamp(-2.0, 2.0)
    one = type(samples)(x[None, None, None].expand(1, 1, 2, dX).clone(), u[None, None, None].expand(1, 1, 2, -1).clone(),
                        torch.zeros(1, 1, 2))
    jac = lambda q, qd, c: comp.task.state_jacobian(q, qd, torch.full_like(c, m))  # noqa: E731
    full = AnalyticDynamics(comp.sim, jac, n, torch.tensor([m])).jacobians(one)
    delta = AnalyticDynamics(comp.sim, jac, n, torch.tensor([m]), task_rows="delta").jacobians(one)
    cond = torch.tensor([m])

    def incr(xv, uv):
        nxt = _full_map(comp, xv, uv, m)
        now = comp.task.state(xv[None, :n], xv[None, n:2 * n], cond)[0]
        out = nxt.clone()
        out[2 * n:] = xv[2 * n:] + nxt[2 * n:] - now[2 * n:]
        return out

    fd = central_jacobian(lambda xv: incr(xv, u), x, 1e-6)
    assert (delta[0][0, 0, 0] - fd).abs().max() < 1e-6 * fd.abs().max()
    assert torch.equal(delta[0][0, 0, 0, : 2 * n], full[0][0, 0, 0, : 2 * n])
    assert torch.equal(delta[1], full[1])
    with pytest.raises(ValueError, match="task_rows"):
        AnalyticDynamics(comp.sim, jac, n, cond, task_rows="half")
