"""The authors' exploration and supervised-step settings (docs/authors_scenario.md 2.3, 2.6, 4):
the noise scale in every sampler, the authors' initial controller, weight decay from the config."""
import math

import pytest
import torch

from dgps.algo.components import build
from dgps.algo.init_controller import authors_pd_policy, init_pd_policy, initial_controller
from dgps.algo.mdgps import initial_state
from dgps.config import ConfigError, InitConfig, compose_dict, to_typed
from dgps.task.noise import exploration_noise
from dgps.task.sampling import sample_local, sample_policy, task_noise
from tests.loop_helpers import small_config

DT = torch.float64


@pytest.mark.parametrize("override, field", [
    ("task.noise_var_scale=0", "task.noise_var_scale"),
    ("task.noise_var_scale=-0.1", "task.noise_var_scale"),
    ("task.noise_renormalize=maybe", "task.noise_renormalize"),
    ("task.policy.weight_decay=-0.005", "task.policy.weight_decay"),
    ("task.init.setpoint=zero", "task.init.setpoint"),
])
def test_bad_values_name_the_field(override, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        to_typed(compose_dict([override]))


def test_defaults_are_todays_behaviour():
    for task in ("planar3", "planar3_heldout", "arm7"):
        t = small_config(f"task={task}").task
        assert (t.noise_var_scale, t.noise_renormalize, t.policy.weight_decay, t.init.setpoint) == \
            (1.0, False, 0.0, "q0")


# ------------------------------------------------------------------------------- initial controller
def test_authors_init_pd_closed_form():
    # u_t = -kp (q + 2 q0) - kd qd (lin_gauss_init.py init_pd, state_to_pd 'joints': k = 2 K x0)
    q0 = torch.tensor([[-1.5708, 0.3491, 0.0349], [0.2, -0.4, 1.1]], dtype=DT)
    T, dX, kp, kd = 7, 12, 0.01, 1e-4
    p = authors_pd_policy(q0, T, dX, kp, kd, variance=1.0)
    K_ref = torch.zeros(3, dX, dtype=DT)
    K_ref[:, :3] = -0.01 * torch.eye(3, dtype=DT)
    K_ref[:, 3:6] = -1e-4 * torch.eye(3, dtype=DT)
    assert p.K.shape == (2, T, 3, dX) and p.K.dtype == DT
    assert torch.equal(p.K, K_ref.expand(2, T, 3, dX))
    x0 = torch.cat([q0, torch.zeros(2, 3, dtype=DT), torch.randn(2, 6, dtype=DT)], 1)  # at rest, any task features
    assert torch.allclose(p.k, (2 * x0 @ K_ref.T)[:, None].expand(2, T, 3), rtol=0, atol=1e-18)
    assert torch.allclose(p.k[:, 0], -0.02 * q0, rtol=0, atol=1e-18)
    assert torch.equal(p.cov, torch.eye(3, dtype=DT).expand(2, T, 3, 3))
    # the action at a state: -0.01 (q + 2 q0) - 1e-4 qd, whatever the task features
    x = torch.randn(2, dX, dtype=DT)
    u = torch.einsum("mij,mj->mi", p.K[:, 3], x) + p.k[:, 3]
    assert torch.allclose(u, -0.01 * (x[:, :3] + 2 * q0) - 1e-4 * x[:, 3:6], rtol=0, atol=1e-15)


def test_setpoint_picks_the_controller_and_q0_is_the_old_formula():
    q0 = torch.tensor([[0.3, -0.2, 0.5]], dtype=DT)
    hold = torch.tensor([[0.1, 2.0, -0.3]], dtype=DT)
    ours = initial_controller(InitConfig(setpoint="q0", kp=1.0, kd=0.3, variance=0.5), q0, 4, 12, hold)
    ref = init_pd_policy(q0, 4, 12, 1.0, 0.3, 0.5, hold_torque=hold)
    assert all(torch.equal(a, b) for a, b in ((ours.K, ref.K), (ours.k, ref.k), (ours.cov, ref.cov)))
    # the old closed form, u = kp (q0 - q) - kd qd + hold
    x = torch.randn(1, 12, dtype=DT)
    u = ours.K[0, 2] @ x[0] + ours.k[0, 2]
    assert torch.allclose(u, 1.0 * (q0[0] - x[0, :3]) - 0.3 * x[0, 3:6] + hold[0], rtol=0, atol=1e-15)
    theirs = initial_controller(InitConfig(setpoint="authors", kp=0.01, kd=1e-4, variance=1.0), q0, 4, 12, hold)
    assert torch.allclose(theirs.k[0, 0], -0.02 * q0[0], rtol=0, atol=1e-18)  # no gravity hold


def test_initial_state_uses_the_authors_controller_when_asked():
    comp = build(small_config("task.init.setpoint=authors", "task.init.kp=0.01", "task.init.kd=1e-4",
                              "task.init.variance=1.0"))
    local = initial_state(comp).local
    q0 = torch.stack([comp.task.conditions[i].q0 for i in comp.train_ids.tolist()]).to(DT)
    n = q0.shape[1]
    assert torch.allclose(local.k.cpu(), (-0.02 * q0)[:, None].expand_as(local.k.cpu()), rtol=0, atol=1e-18)
    assert torch.equal(local.K[..., :n, :n].cpu(), -0.01 * torch.eye(n, dtype=DT).expand_as(local.K[..., :n, :n].cpu()))
    assert torch.equal(local.cov.cpu(), torch.eye(n, dtype=DT).expand_as(local.cov.cpu()))


# ------------------------------------------------------------------------------- noise in the samplers
def test_local_samples_explore_with_the_renormalized_scaled_noise():
    # u = K x + k + chol(C_t) n with each trajectory's n of empirical variance 0.1 per dimension
    cfg = small_config("task.sample_action=commanded", "task.noise_var_scale=0.1", "task.noise_renormalize=true",
                       "task.noise_smooth_sigma=5.0")
    comp = build(cfg)
    local = initial_state(comp).local
    samples, _ = sample_local(comp, local, 2)
    x, u = samples.x.to(DT).cpu(), samples.u.to(DT).cpu()
    K, k, chol = (t.cpu().to(DT) for t in (local.K, local.k, local.chol))
    resid = u - torch.einsum("mtij,mntj->mnti", K, x) - k[:, None]
    n = torch.linalg.solve_triangular(chol[:, None].expand(*resid.shape[:3], 3, 3), resid[..., None],
                                      upper=False).squeeze(-1)
    ref = task_noise(cfg.task, cfg.seed, 2, comp.train_ids.tolist(), cfg.samples, cfg.horizon, 3)
    assert torch.allclose(n, ref, rtol=0, atol=1e-9)
    var = ((n - n.mean(2, keepdim=True)) ** 2).mean(2)
    assert torch.allclose(var, torch.full_like(var, 0.1), rtol=0, atol=1e-9)


def test_global_policy_rollouts_carry_the_same_scale():
    # on-policy samples (algo.sample_from=global) and the evaluation's noisy rollouts share
    # noisy_policy_rollouts: scale 0.1 without renormalizing is sqrt(0.1) times today's noise
    cov = torch.tensor([[0.5, 0.1, 0.0], [0.1, 0.3, 0.0], [0.0, 0.0, 0.2]], dtype=DT)
    out = {}
    for scale in (1.0, 0.1):
        comp = build(small_config("algo.sample_from=global", "task.sample_action=commanded",
                                  f"task.noise_var_scale={scale}"))
        comp.policy.action_cov.copy_(cov)
        samples, _ = sample_policy(comp, 1)
        M, N, T = comp.task.n_train, comp.cfg.samples, comp.cfg.horizon
        with torch.no_grad():
            mean = comp.policy(samples.x.reshape(-1, comp.task.dX)).to(DT).view(M, N, T, -1)
        out[scale] = samples.u.to(DT) - mean
    base = exploration_noise(comp.cfg.seed, 1, comp.train_ids.tolist(), N, T, 3, comp.cfg.task.noise_smooth_sigma)
    torch.testing.assert_close(out[1.0], base @ torch.linalg.cholesky(cov).mT, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out[0.1], math.sqrt(0.1) * base @ torch.linalg.cholesky(cov).mT,
                               rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------- weight decay from the config
def test_the_run_builds_its_optimizer_with_the_configured_weight_decay(tmp_path):
    from dgps.run.checkpoint import load_for_resume
    from dgps.run.runner import run

    run(small_config("iterations=1", "task.policy.weight_decay=0.005", "record=false", "figures=false",
                     "pipeline=false"), tmp_path)
    ck = load_for_resume(tmp_path / "checkpoints" / "last.pt")
    groups = ck["optimizer"]["param_groups"]
    assert len(groups) == 1 and groups[0]["weight_decay"] == 0.005
