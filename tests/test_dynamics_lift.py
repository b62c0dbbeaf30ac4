"""Joint-state fit lifted by the kinematics (dgps/dynamics/joint_lift.py, `dynamics.fit_state=joint`)."""
import pytest
import torch

from dgps.dynamics.fitted import FittedDynamics, fitted_config
from dgps.dynamics.joint_lift import JointSpaceFittedDynamics
from dgps.lqg.forward import state_marginals
from dgps.algo.components import build
from dgps.algo.mdgps import initial_state
from dgps.dynamics.central_differences import central_jacobian
from dgps.task.sampling import SampleBatch, sample_local
from tests.loop_helpers import small_config


def _setup(*overrides):
    comp = build(small_config("horizon=40", "samples=4", *overrides))
    local = initial_state(comp).local
    samples, _ = sample_local(comp, local, 0)
    return comp, local, samples


def _lifted(comp, cfg=None):
    inner = FittedDynamics(cfg or fitted_config(n_clusters=4, em_iters=20))
    return JointSpaceFittedDynamics(inner, lambda q, qd, c: comp.task.state_jacobian(q, qd, c),
                                    comp.robot.n_joints, comp.train_ids)


def _fd_state_jacobian(comp, s, cond, h=1e-6):
    """d state / d [q, qd] by central differences of `task.state` (float64), [dX, 2n]."""
    n = comp.robot.n_joints
    return central_jacobian(lambda sv: comp.task.state(sv[None, :n], sv[None, n:], torch.tensor([cond]))[0], s, h)


@pytest.mark.parametrize("task", ["planar3", "arm7"])
def test_joint_rows_are_the_joint_fit_and_task_rows_follow_the_kinematics(task):
    comp, _, samples = _setup(f"task={task}")
    n, dX, dU = comp.robot.n_joints, comp.task.dX, comp.task.dU
    j = 2 * n
    dyn = _lifted(comp).update(samples)
    # the same fit of [q, qd] alone, done independently
    ref = FittedDynamics(fitted_config(n_clusters=4, em_iters=20)).update(
        SampleBatch(samples.x[..., :j], samples.u, samples.cost, samples.valid))
    assert torch.allclose(dyn.F[..., :j, :j], ref.F[..., :j], rtol=0, atol=1e-12)
    assert torch.allclose(dyn.F[..., :j, dX:], ref.F[..., j:], rtol=0, atol=1e-12)
    assert torch.allclose(dyn.f[..., :j], ref.f, rtol=0, atol=1e-12)
    assert torch.allclose(dyn.cov[..., :j, :j], ref.cov, rtol=0, atol=1e-12)
    # nothing depends on the task features of x_t: they are functions of q_t
    assert torch.equal(dyn.F[..., j:dX], torch.zeros_like(dyn.F[..., j:dX]))
    # task rows = J(sbar_{t+1}) [joint rows], J by finite differences of the state map
    xbar = samples.x.to(torch.float64).mean(1)
    for m, t in [(0, 0), (comp.task.n_train - 1, 17), (1, 37)]:
        J = _fd_state_jacobian(comp, xbar[m, t + 1, :j], m)
        assert torch.allclose(dyn.F[m, t, j:], J[j:] @ torch.cat([ref.F[m, t, :, :j],
                                                                 torch.zeros(j, dX - j, dtype=torch.float64),
                                                                 ref.F[m, t, :, j:]], -1),
                              rtol=1e-6, atol=1e-7)
        # the model passes through the samples' mean: F zbar + f = xbar_{t+1} to first order
        zbar = torch.cat([xbar[m, t], samples.u.to(torch.float64).mean(1)[m, t]])
        pred = dyn.F[m, t] @ zbar + dyn.f[m, t]
        assert torch.allclose(pred, xbar[m, t + 1], atol=1e-6 * (1 + xbar[m, t + 1].abs().max()))
    assert dyn.F.shape == (comp.task.n_train, samples.T, dX, dX + dU)


def test_forward_pass_keeps_the_constant_offset_of_target_and_obstacle_terms():
    """On every sample g_pos - o_pos = obstacle - target; the lifted model's predicted state
    distribution keeps that difference's variance at the floor, where the whole-state
    regression (the paper's fit) lets it grow along the horizon."""
    comp, local, samples = _setup("horizon=120")
    lay = comp.task.layout
    npos = 2
    g = torch.arange(lay.g_slice.start, lay.g_slice.start + npos)
    o = torch.arange(lay.o_slice.start, lay.o_slice.start + npos)
    x = samples.x
    assert torch.allclose(x[..., g] - x[..., o], (x[..., g] - x[..., o])[:, :1, :1], atol=1e-9)

    def offset_variance(dyn):
        _, S = state_marginals(local.K, local.k, local.cov, dyn)
        D = torch.zeros(S.shape[-1], npos, dtype=torch.float64)
        D[g, torch.arange(npos)] = 1.0
        D[o, torch.arange(npos)] = -1.0
        return (D.T @ S @ D).diagonal(dim1=-2, dim2=-1).sum(-1)  # [M, T]

    lifted = offset_variance(_lifted(comp).update(samples))
    whole = offset_variance(FittedDynamics(fitted_config(n_clusters=4, em_iters=20)).update(samples))
    assert float(lifted.max()) < 1e-4
    assert float(whole[:, -2].mean()) > 10 * float(lifted[:, -2].max())


def test_state_dict_round_trip_and_bad_input():
    comp, _, samples = _setup()
    a = _lifted(comp)
    a.update(samples)
    b = _lifted(comp)
    b.load_state_dict(a.state_dict())
    da, db = a.update(samples), b.update(samples)
    assert torch.equal(da.F, db.F) and torch.equal(da.cov, db.cov)
    with pytest.raises(ValueError, match="task_floor"):
        JointSpaceFittedDynamics(FittedDynamics(), lambda *a: None, 3, comp.train_ids, task_floor=0.0)
    short = SampleBatch(samples.x[..., :4], samples.u, samples.cost, samples.valid)
    with pytest.raises(ValueError, match="2n"):
        a.update(short)


def test_config_selects_the_model():
    comp = build(small_config())
    assert isinstance(comp.dynamics_model, JointSpaceFittedDynamics)
    comp = build(small_config("dynamics.fit_state=full"))  # the paper's whole-state fit
    assert isinstance(comp.dynamics_model, FittedDynamics)
