"""The learning fixes' options (RESULTS.md, "differences"): trajectory optimization only, the
applied torques in the samples, clipped supervised targets, the paper preset, sample distances."""
import csv

import pytest
import torch

from dgps.lqg.kl import kl_divergence
from dgps.algo.components import build
from dgps.algo.mdgps import initial_state, iteration
from dgps.run.callbacks import PhaseTimer
from dgps.run.runner import run
from dgps.task.sampling import sample_local
from dgps.policy.network import make_optimizer, supervised_targets
from tests.loop_helpers import small_config


def _one_iteration(*overrides):
    cfg = small_config(*overrides, "pipeline=false", "record=false", "figures=false")
    comp = build(cfg)
    st = initial_state(comp)
    opt = make_optimizer(comp.policy, lr=cfg.task.policy.lr)
    before = {k: v.clone() for k, v in comp.policy.state_dict().items()}
    new, out = iteration(comp, st, opt, torch.Generator().manual_seed(0), PhaseTimer())
    return cfg, comp, st, new, out, before


def test_trajopt_trust_region_is_centred_on_the_previous_controller_and_trains_no_policy():
    _, comp, st, new, out, before = _one_iteration("algo=trajopt")
    m = out["metrics"]
    # the dual solve's KL is to the previous local controller: recompute it independently
    kl = kl_divergence(new.local, st.local, new.prev["dyn"])
    for i in range(comp.task.n_train):
        assert abs(float(kl[i]) - m[f"kl_prior_c{i}"]) <= 1e-6 * max(1.0, abs(float(kl[i])))
        assert m[f"kl_prior_c{i}"] <= 1.1 * m[f"eps_c{i}"]
    assert new.prev["pbar"] is st.local  # the step rule's "pbar" is the previous controller
    after = comp.policy.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # no supervised step
    assert out["global_rollouts"] is None and "final_dist_train" not in m
    assert 0 < m["sample_dist_train"] < 2.0


def test_trajopt_run_writes_sample_distances_and_no_policy_columns(tmp_path):
    rows = run(small_config("algo=trajopt", "record=false", "figures=false"), tmp_path)
    assert len(rows) == 2
    with open(tmp_path / "metrics.csv") as fh:
        table = list(csv.DictReader(fh))
    assert "final_dist_train" not in table[0] and "supervised_loss" not in table[0]
    for r in table:
        assert float(r["sample_dist_train"]) > 0 and float(r["sample_dist_c0"]) > 0


def test_samples_record_the_applied_torque_by_default_and_the_command_on_request():
    us = {}
    for mode in ("applied", "commanded"):
        comp = build(small_config(f"task.sample_action={mode}", "task.init.variance=25.0"))
        lim = comp.robot.torque_limit
        samples, _ = sample_local(comp, initial_state(comp).local, 0)
        us[mode] = samples.u
    assert bool((us["commanded"].abs() > lim).any())  # variance 25: many commands beyond +-3 N m
    assert bool((us["applied"].abs() <= lim).all())
    torch.testing.assert_close(us["applied"], torch.maximum(torch.minimum(us["commanded"], lim), -lim))


def test_supervised_targets_clipped_to_the_torque_limits():
    comp = build(small_config("task.init.variance=25.0"))
    st = initial_state(comp)
    samples, _ = sample_local(comp, st.local, 0)
    from dgps.lqg import LinearGaussianPolicy
    big = LinearGaussianPolicy(st.local.K, 10 * st.local.k + 5.0, st.local.cov)
    lim = comp.robot.torque_limit
    x, mu, _ = supervised_targets(samples, big)
    xc, muc, _ = supervised_targets(samples, big, action_limit=lim)
    assert torch.equal(x, xc)
    assert bool((mu.abs() > lim).any()) and bool((muc.abs() <= lim).all())
    inside = (mu.abs() <= lim)
    assert torch.equal(mu[inside], muc[inside])


def test_paper_preset_restores_the_paper_values_for_both_tasks():
    for task in ("planar3", "arm7"):
        c = small_config(f"task={task}", "preset=paper")
        assert (c.task.yaw, c.task.sample_action, c.task.cost.g_weights, c.task.init.variance) == \
            ("wrapped", "commanded", None, 1.0)
        assert (c.algo.pbar_method, c.algo.clip_targets, c.algo.base_kl_step) == ("regression", False, 0.1)
        assert c.dynamics.fit_state == "full"
        assert (c.task.rotation, c.task.policy.precision_clip) == ("log", 0.0)
        assert c.algo.chi == 0.4 and c.algo.xi == 60.0 and c.samples == 3  # untouched by the preset
    # task-specific paper values (conf/preset_task/): planar3's stage weight; arm7's is its default
    assert small_config("preset=paper").task.cost.w4 == 10.0
    assert small_config("task=planar3_heldout", "preset=paper").task.cost.w4 == 10.0
    assert small_config("task=arm7", "preset=paper").task.cost.w4 == small_config("task=arm7").task.cost.w4 == 30.0
    assert small_config("preset=paper", "task.cost.w4=5").task.cost.w4 == 5  # the command line still wins
    d = small_config()
    assert (d.task.yaw, d.task.sample_action, d.algo.clip_targets) == ("unwrapped", "applied", True)
    assert (d.task.cost.w4, d.dynamics.fit_state, d.algo.sample_from) == (1000.0, "joint", "local")
    a = small_config("task=arm7")
    assert (a.task.rotation, a.task.policy.precision_clip) == ("matrix", 2.0)
    assert (d.task.rotation, d.task.policy.precision_clip) == ("log", 0.0)  # planar3: unused, none


def test_on_policy_samples_are_the_network_plus_its_scaled_exploration_noise():
    from dgps.algo.mdgps import sample_global
    from dgps.task.sampling import sample_policy
    from dgps.task.noise import exploration_noise

    comp = build(small_config("algo.sample_from=global", "task.sample_action=commanded"))
    cov = torch.tensor([[0.5, 0.1, 0.0], [0.1, 0.3, 0.0], [0.0, 0.0, 0.2]], dtype=torch.float64)
    comp.policy.action_cov.copy_(cov)
    samples, ro = sample_policy(comp, 1)
    M, N, T = comp.task.n_train, comp.cfg.samples, comp.cfg.horizon
    assert samples.x.shape[:3] == (M, N, T)
    with torch.no_grad():
        mean = comp.policy(samples.x.reshape(-1, comp.task.dX)).to(torch.float64).view(M, N, T, -1)
    noise = exploration_noise(comp.cfg.seed, 1, comp.train_ids.tolist(), N, T, comp.task.dU,
                              comp.cfg.task.noise_smooth_sigma).to(torch.float64)
    torch.testing.assert_close(samples.u - mean, noise @ torch.linalg.cholesky(cov).mT, rtol=1e-5, atol=1e-5)
    # with no noise the samples are the evaluation rollouts of the same network
    comp.policy.action_cov.copy_(torch.zeros_like(cov) + 1e-30 * torch.eye(3, dtype=torch.float64))
    quiet, _ = sample_policy(comp, 1)
    ev, _ = sample_global(comp)
    torch.testing.assert_close(quiet.x[:, 0], ev.x[:M], rtol=1e-5, atol=1e-5)


def test_on_policy_loop_samples_the_network_after_iteration_0_and_is_checked():
    import pytest
    from dgps.config import ConfigError

    cfg = small_config("algo=mdgps", "algo.sample_from=global", "record=false", "figures=false")
    comp = build(cfg)
    st = initial_state(comp)
    opt = make_optimizer(comp.policy, lr=cfg.task.policy.lr)
    gen = torch.Generator().manual_seed(0)
    st1, out0 = iteration(comp, st, opt, gen, PhaseTimer())
    local0, _ = sample_local(comp, st.local, 0)
    assert torch.equal(out0["samples"].x, local0.x)  # iteration 0: the initial controllers
    st2, out1 = iteration(comp, st1, opt, gen, PhaseTimer())
    from_local, _ = sample_local(comp, st1.local, 1)
    assert not torch.allclose(out1["samples"].x, from_local.x)  # iteration 1: the network
    assert st1.ahead is None  # nothing sampled ahead: the samples need the new network
    with pytest.raises(ConfigError, match="algo.sample_from"):
        small_config("algo=trajopt", "algo.sample_from=global")
    with pytest.raises(ConfigError, match="algo.sample_from"):
        small_config("algo.sample_from=policy")


def test_policy_variance_floor_reaches_the_network_after_the_supervised_step():
    floor = 50.0  # far above what the closed form gives (<= the initial variance 0.5)
    _, comp, _, _, _, _ = _one_iteration("algo=mdgps", f"task.policy.min_var={floor}")
    var = comp.policy.action_cov.diagonal()
    assert torch.allclose(var, torch.full_like(var, floor))


def test_precision_clip_changes_the_supervised_step_and_not_the_covariance():
    _, plain, _, _, _, _ = _one_iteration("algo=mdgps")
    _, clipped, _, _, _, _ = _one_iteration("algo=mdgps", "task.policy.precision_clip=1.0")
    # Sigma_theta comes from the unclipped precisions: the same
    torch.testing.assert_close(clipped.policy.action_cov, plain.policy.action_cov)
    # the network was fitted to other weights: its parameters differ
    diff = max(float((a - b).abs().max().detach()) for a, b in zip(plain.policy.parameters(), clipped.policy.parameters()))
    assert diff > 1e-6


@pytest.mark.parametrize("value", [-1.0, 0.5])
def test_precision_clip_out_of_range_is_refused_by_name(value):
    from dgps.config import compose
    with pytest.raises(ValueError, match="task.policy.precision_clip"):
        compose([f"task.policy.precision_clip={value}"], check_task=False)
