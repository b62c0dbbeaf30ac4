"""Numerical guards: blown-up samples are excluded and counted, NaN never reaches the network, the
checkpoints or metrics.csv, and the run goes on."""
import csv
import logging
import math

import pytest
import torch

from dgps.run.finite import NonFiniteError, clean_metrics, find_nonfinite
from dgps.task.cost import mean_expansion_over_usable
from dgps.run.run_io import MetricsTable, load_checkpoint, read_metrics, save_checkpoint
from dgps.task.rollouts import rollout
from dgps.task.sampling import SampleBatch
from tests.loop_helpers import small_config


# ------------------------------------------------------------------ unit level
def _toy_step(q, qd, u):
    return q + 0.1 * qd, 0.9 * qd + u


def test_rollout_flags_blown_up_trajectory_and_leaves_others_untouched():
    B, n, T = 4, 2, 6
    q0 = torch.arange(B * n, dtype=torch.float64).view(B, n) / 10
    act = lambda t, x: -0.5 * x[:, :n]  # noqa: E731
    state = lambda q, qd: torch.cat([q, qd], -1)  # noqa: E731
    ref = rollout(_toy_step, state, q0, torch.zeros_like(q0), T, act)
    calls = []

    def bad_step(q, qd, u):
        q2, qd2 = _toy_step(q, qd, u)
        if len(calls) == 3:
            q2 = q2.clone()
            q2[2, 0] = float("nan")
        calls.append(1)
        return q2, qd2

    ro = rollout(bad_step, state, q0, torch.zeros_like(q0), T, act)
    assert ro.finite.tolist() == [True, True, False, True]
    assert ro.fail_step.tolist() == [-1, -1, 3, -1]
    assert ro.failures() == [(2, 3, "non-finite state or action")]
    keep = torch.tensor([0, 1, 3])
    assert torch.equal(ro.x[keep], ref.x[keep]) and torch.equal(ro.q[keep], ref.q[keep])
    assert torch.isfinite(ro.x).all() and torch.isfinite(ro.q).all()  # frozen at zero, no NaN travels


def test_rollout_flags_nonfinite_action():
    q0 = torch.zeros(2, 1, dtype=torch.float64)
    act = lambda t, x: torch.where(torch.tensor([[False], [t == 2]]), torch.full_like(x[:, :1], math.inf),  # noqa
                                   torch.zeros_like(x[:, :1]))
    ro = rollout(_toy_step, lambda q, qd: torch.cat([q, qd], -1), q0, q0.clone(), 4, act)
    assert ro.finite.tolist() == [True, False] and ro.fail_step.tolist() == [-1, 2]
    assert torch.isfinite(ro.u).all()


def test_find_nonfinite_paths_and_clean_metrics():
    state = {"a": torch.ones(2), "b": [torch.tensor([1.0, math.nan])], "c": {"d": math.inf}, "e": 3, "s": "x",
             "i": torch.tensor([1, 2])}
    assert find_nonfinite(state) == ["b[0]", "c.d"]
    row, bad = clean_metrics({"x": 1.0, "y": math.nan, "z": -math.inf, "s": "none", "n": 2})
    assert row == {"x": 1.0, "y": None, "z": None, "s": "none", "n": 2} and bad == ["y", "z"]


def test_metrics_table_writes_none_as_empty_and_refuses_nan(tmp_path):
    t = MetricsTable(tmp_path / "m.csv")
    t.append({"iteration": 0, "d": 0.5})
    t.append({"iteration": 1, "d": None})
    with pytest.raises(ValueError, match="d is not finite"):
        t.append({"iteration": 2, "d": math.nan})
    assert len(t.rows) == 2  # the refused row is not kept
    text = (tmp_path / "m.csv").read_text()
    assert "nan" not in text.lower() and text.splitlines()[2] == "1,"
    back = read_metrics(tmp_path / "m.csv")
    assert back[0]["d"] == 0.5 and math.isnan(back[1]["d"])


def test_checkpoint_refuses_nonfinite_state_and_keeps_the_old_one(tmp_path):
    p = tmp_path / "last.pt"
    save_checkpoint(p, {"w": torch.ones(3), "iteration": 1})
    with pytest.raises(NonFiniteError, match=r"w"):
        save_checkpoint(p, {"w": torch.tensor([1.0, math.nan, 0.0]), "iteration": 2})
    ck = load_checkpoint(p)
    assert ck["iteration"] == 1 and torch.equal(ck["w"], torch.ones(3))
    assert sorted(x.name for x in tmp_path.iterdir()) == ["last.pt"]  # no temporary file left


def test_kill_callback_fires_once_at_its_point_and_rejects_bad_spec():
    import signal

    from tests.crash_entry import KillCallback, KillingRollouts

    with pytest.raises(ValueError, match="DGPS_TEST_KILL_AT"):
        KillCallback("phase=sampling")
    with pytest.raises(ValueError, match="DGPS_TEST_KILL_AT"):
        KillCallback("iteration=1,phase=sampling,after=step")  # no such point inside a phase
    sent = []
    obs = KillCallback("iteration=5,phase=sampling", kill=sent.append)
    obs.phase_started("sampling", 0)  # other iteration: no-op
    obs.phase_started("dual_solve", 5)  # other phase: no-op
    obs.rollout_done()
    assert sent == []
    obs.phase_started("sampling", 5)
    obs.phase_started("sampling", 5)  # once only
    assert sent == [signal.SIGKILL]
    sent.clear()

    class Engine:  # a rollout engine that records what it computed
        name = "kernels"
        computed = []

        def network(self, *args):
            self.computed.append(args)
            return "rollouts"

    obs = KillCallback("iteration=1,phase=evaluation,after=rollout,signal=TERM",
                       kill=lambda sig: sent.append((sig, len(Engine.computed))))
    engine = KillingRollouts(Engine(), obs)
    assert engine.name == "kernels"
    obs.phase_started("evaluation", 0)
    assert engine.network(0) == "rollouts"  # a rollout of another iteration's phase: no-op
    obs.phase_started("sampling", 1)
    engine.network(1)  # of another phase: no-op
    obs.phase_started("evaluation", 1)  # the phase start itself is not the point
    assert sent == []
    assert engine.network(2) == "rollouts"  # the kill comes once the rollout is computed, before it is returned
    engine.network(3)
    assert sent == [(signal.SIGTERM, 3)]  # once only
    sent.clear()
    obs = KillCallback("iteration=0,phase=checkpoint_write", kill=sent.append)
    obs.metrics_written(0)
    obs.checkpointed(0)
    obs.checkpoint_written(0)
    assert sent == [signal.SIGKILL]


def test_cost_expansion_over_usable_samples_only():
    from dgps.task.reaching import ReachingTask

    cfg = small_config()
    task = ReachingTask.from_config(cfg.task)
    g = torch.Generator().manual_seed(0)
    M, N, T = task.n_train, 3, 5
    x = 0.3 * torch.randn(M, N, T, task.dX, generator=g, dtype=torch.float64)
    x[..., task.layout.o_pos_slice] += 0.4  # away from the obstacle surface
    u = torch.randn(M, N, T, task.dU, generator=g, dtype=torch.float64)
    valid = torch.ones(M, N, dtype=torch.bool)
    valid[:, 1] = False  # one failed sample per condition: its states are garbage (zeroed)
    x[:, 1] = 0.0
    s = SampleBatch(x, u, torch.zeros(M, N, T), valid)
    got = mean_expansion_over_usable(task.cost, s)
    keep = torch.tensor([0, 2])
    ref = task.cost.expand(x[:, keep], u[:, keep])  # independent: expand only the usable samples
    for a, b in ((got.L, ref.L), (got.l, ref.l), (got.c, ref.c)):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    naive = task.cost.expand(x, u)
    assert not torch.allclose(naive.l, ref.l)  # the failed sample would have mattered


# ------------------------------------------------------------------ the loop
@pytest.fixture
def blowup(monkeypatch):
    """Inject failures into the loop's rollouts (the kernels flag both): local sample 4
    (condition 1, sample 1) at step 7 of iteration 1's sampling (a NaN in its controller's
    offset), and the global policy's rollout from condition 0 in iteration 1's evaluation (a
    start velocity of 1e200, which overflows in the first step)."""
    import dgps.task.rollouts as rollouts  # the loop's rollouts run through accel.rollouts (KernelRollouts)

    orig_local, orig_global = rollouts.simulate_linear_gaussian, rollouts.simulate_mlp
    calls = {0: 0, 1: 0}  # per kind of rollout: the iteration it belongs to

    def local(sim, frames, q0, qd0, K, offset):
        it = calls[0]
        calls[0] += 1
        if it == 1:
            offset = offset.clone()
            offset[4, 7, 0] = float("nan")
        return orig_local(sim, frames, q0, qd0, K, offset)

    def policy(sim, frames, q0, qd0, *args):
        it = calls[1]
        calls[1] += 1
        if it == 1:
            qd0 = qd0.clone()
            qd0[0] = 1e200
        return orig_global(sim, frames, q0, qd0, *args)

    monkeypatch.setattr(rollouts, "simulate_linear_gaussian", local)
    monkeypatch.setattr(rollouts, "simulate_mlp", policy)
    return calls


def test_blown_up_samples_are_excluded_counted_and_the_run_finishes(tmp_path, blowup, caplog):
    cfg = small_config("iterations=3", "record=false", "figures=false", "horizon=30", "samples=3")
    with caplog.at_level(logging.WARNING):
        from dgps.run.runner import run

        rows = run(cfg, tmp_path)
    assert len(rows) == 3
    assert [r["n_failed_samples"] for r in rows] == [0, 1, 0]
    assert [r["n_failed_policy_rollouts"] for r in rows] == [0, 1, 0]
    assert rows[1]["final_dist_c0"] is None and rows[1]["n_nonfinite_metrics"] >= 1
    assert rows[1]["final_dist_train"] is not None  # mean over the finite conditions
    assert "condition 1 sample 1 excluded from every fit: simulation non-finite at step 7" in caplog.text
    with open(tmp_path / "metrics.csv") as fh:
        table = list(csv.DictReader(fh))
    assert table[1]["final_dist_c0"] == ""
    cells = [v.strip().lower() for r in table for v in r.values()]
    assert not any(v in ("nan", "inf", "-inf", "+inf", "infinity", "-infinity") for v in cells)
    ck = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert find_nonfinite(ck) == []
    assert all(torch.isfinite(v).all() for v in ck["policy"].values() if v.is_floating_point())
    # the failed sample is in the dynamics buffer only as an excluded tuple
    oks = ck["dynamics_model"]["buffer_ok"]
    assert any(not bool(ok.all()) for ok in oks)
    assert not bool(oks[1][1, 1]) and bool(oks[1][0].all())


def test_nonfinite_supervised_step_is_rolled_back(tmp_path, monkeypatch):
    import dgps.algo.mdgps as mdgps
    from dgps.run.runner import run

    orig = mdgps.supervised_update
    n = {"calls": 0}

    def poisoned(comp, *a, **k):
        loss = orig(comp, *a, **k)
        n["calls"] += 1
        if n["calls"] == 3:  # iteration 0 calls it twice; this is iteration 1's step 9
            with torch.no_grad():
                next(comp.policy.parameters())[0, 0] = float("nan")
        return loss

    monkeypatch.setattr(mdgps, "supervised_update", poisoned)
    cfg = small_config("iterations=3", "record=false", "figures=false")
    rows = run(cfg, tmp_path)
    assert [r["policy_update_ok"] for r in rows] == [1, 0, 1]
    ck = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert find_nonfinite(ck) == []
    for i in range(3):
        w = torch.load(tmp_path / "checkpoints" / f"policy_iter{i:03d}.pt")
        assert find_nonfinite(w) == []
    assert "nan" not in (tmp_path / "metrics.csv").read_text().lower()


def test_interrupted_atomic_write_leaves_the_old_file(tmp_path):
    """A second Ctrl-C (KeyboardInterrupt) during a checkpoint write: the old checkpoint stays intact."""
    p = tmp_path / "last.pt"
    save_checkpoint(p, {"iteration": 1})

    def interrupt():
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(p, {"iteration": 2}, before_replace=interrupt)
    assert load_checkpoint(p)["iteration"] == 1
    assert [x.name for x in tmp_path.iterdir()] == ["last.pt"]


def test_a_failure_in_the_pipeline_thread_surfaces_in_its_own_iteration(tmp_path, monkeypatch):
    """Iteration 1's dynamics fit fails (deterministically: the model's second update). The
    pipeline runs it ahead during iteration 0; the error must still come from iteration 1, after
    iteration 0's checkpoint, with the model as it was (as with pipeline=false)."""
    from dgps.dynamics.fitted import FittedDynamics
    from dgps.run.runner import run

    orig, seen = FittedDynamics.update, []

    def update(self, samples):
        seen.append(self.n_updates)
        if self.n_updates == 1:
            raise ValueError("samples: planted failure of the second fit")
        return orig(self, samples)

    monkeypatch.setattr(FittedDynamics, "update", update)
    cfg = small_config("iterations=3", "record=false", "figures=false")
    with pytest.raises(ValueError, match="planted failure"):
        run(cfg, tmp_path)
    assert seen == [0, 1, 1]  # ahead in iteration 0's pipeline thread, then again in iteration 1
    ck = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
    assert ck["iteration"] == 1 and len(ck["metrics"]) == 1
    assert ck["dynamics_model"]["n_updates"] == 1
