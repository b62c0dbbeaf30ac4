"""The MDGPS loop end to end on tiny problems: outputs, recordings, identical noise, determinism."""
import csv
import math

import pytest
import torch

from dgps.algo.components import build
from dgps.algo.mdgps import initial_state
from dgps.run.runner import run
from dgps.task.sampling import sample_local
from dgps.run.recording import read_summary
from tests.loop_helpers import small_config


@pytest.mark.parametrize("algo", ["mdgps", "bmdgps", "dmdgps", "mdgps_drop_worst"])
def test_short_run_writes_every_output(tmp_path, algo):
    cfg = small_config(f"algo={algo}")
    rows = run(cfg, tmp_path)
    assert len(rows) == cfg.iterations
    for name in ("metrics.csv", "rollouts.rrd", "checkpoints/last.pt", "figures/learning.png",
                 "figures/constraints.png"):
        assert (tmp_path / name).exists(), name
    with open(tmp_path / "metrics.csv") as fh:
        table = list(csv.DictReader(fh))
    assert [int(r["iteration"]) for r in table] == list(range(cfg.iterations))
    for key in ("safe_cost_total", "n_touch", "n_unsafe", "mean_sample_cost", "final_dist_train",
                "final_dist_test", "kl_prior_c0", "eta_c0", "omega_c0", "nu_c0", "feasible_c0",
                "seconds_dual_solve", "seconds_sampling"):
        assert key in table[0], key
        assert all(r[key] not in ("", "nan", "inf") for r in table), key
    summary = read_summary(tmp_path / "rollouts.rrd")
    assert set(summary["/world/train_0/sample_0/arm"]) >= {"iteration", "sim_time"}
    assert "/world/train_0/sample_0/links" in summary and "/world/test_0/policy/links" in summary
    assert "/world/train_0/obstacle" in summary and "/world/train_0/target" in summary
    assert "/world/test_0/policy/arm" in summary
    assert "iteration" in summary["/metrics/safe_cost_total"]


def test_first_iteration_samples_identical_across_variants():
    xs = []
    for algo in ("mdgps", "bmdgps", "dmdgps", "mdgps_drop_worst"):
        comp = build(small_config(f"algo={algo}"))
        samples, _ = sample_local(comp, initial_state(comp).local, 0)
        xs.append((samples.x, samples.u))
    for x, u in xs[1:]:
        assert torch.equal(x, xs[0][0]) and torch.equal(u, xs[0][1])


def test_same_seed_same_metrics_other_seed_differs(tmp_path):
    def metrics(seed, d):
        rows = run(small_config(f"seed={seed}", "record=false", "figures=false"), d)
        return [{k: v for k, v in r.items() if not k.startswith("seconds")} for r in rows]

    a = metrics(0, tmp_path / "a")
    b = metrics(0, tmp_path / "b")
    c = metrics(1, tmp_path / "c")
    assert a == b
    assert a != c


def test_local_cost_falls_without_obstacle(tmp_path):
    """On an obstacle-free condition (obstacle far away) MDGPS lowers the mean sample cost."""
    far = "{q0:[-90.0,20.0,2.0],target:[0.369,0.651,83.9],obstacle:[5.0,5.0]}"
    cfg = small_config("algo=mdgps", f"task.train=[{far}]", "task.test=[]", "iterations=5", "horizon=40",
                       "samples=5", "record=false", "figures=false", "task.policy.iterations=100")
    rows = run(cfg, tmp_path)
    costs = [r["mean_sample_cost"] for r in rows]
    assert all(r["safe_cost_total"] == 0.0 for r in rows)  # the obstacle is out of reach
    # the best of the last three iterations: single iterations of a 5-sample, T = 40 run can step
    # back (the joint-state fit's run goes 105k, 86k, 63k, 57k, 85k, then 55k, 47k, 40k)
    assert min(costs[-3:]) < 0.8 * costs[0], costs


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("dynamics", ["fitted", "analytic"])
def test_whole_loop_runs_on_cuda(tmp_path, dynamics):
    # device=cuda end to end, three iterations so that the step-size rule and the warm start
    # (state kept on the CPU between iterations) run too; metrics stay finite
    cfg = small_config("device=cuda", "algo=dmdgps", f"dynamics={dynamics}", "iterations=3",
                       "record=false", "figures=false")
    run(cfg, tmp_path)
    with open(tmp_path / "metrics.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 3
    assert all(float(r["final_dist_c0"]) >= 0 for r in rows)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_gpu_kernels_run_the_loop_with_the_default_gpu_metrics(tmp_path):
    # the block sweep kernel and the graphed supervised loop against accel=gpu's thread kernel
    # and packed loop: the same run to 1e-5 relative (the kernels agree to 1e-11 on a sweep, the
    # graphed loop is the packed one's kernels; tests/test_lqg_tiles.py, test_policy_graphed.py)
    base = ["device=cuda", "accel=gpu", "algo=dmdgps", "iterations=2", "record=false", "figures=false"]
    run(small_config(*base, "accel.sweep=warp"), tmp_path / "a")
    run(small_config(*base, "accel.sweep=warp_tiles", "accel.supervised=graphed"), tmp_path / "b")
    rows = []
    for d in ("a", "b"):
        with open(tmp_path / d / "metrics.csv") as fh:
            rows.append(list(csv.DictReader(fh)))
    assert len(rows[0]) == len(rows[1]) == 2
    for ra, rb in zip(*rows):
        for k in ("final_dist_train", "mean_sample_cost", "eta_c0", "kl_prior_c0", "supervised_loss"):
            assert math.isclose(float(ra[k]), float(rb[k]), rel_tol=1e-5, abs_tol=1e-9), (k, ra[k], rb[k])


def test_laplace_costs_of_stacked_triples_equal_one_forward_pass_each():
    # the step-size rule evaluates up to five (policy, dynamics, cost) triples at once
    from dgps.lqg import expected_cost, forward_pass
    from tests.lqg_problems import random_problem
    from dgps.lqg.backends import laplace_costs

    probs = [random_problem(M=M, T=7, dX=3, dU=2, seed=s) for M, s in ((2, 0), (3, 1), (2, 2))]
    triples = [(prior, dyn, cost) for dyn, cost, prior, _good, _bad in probs]
    # torch: one pass for all, pieces packed into blocks, one condition a pass; warp: a launch each
    for backend, block in (("torch", 64), ("torch", 2), ("torch", 1), ("warp", 64)):
        got = laplace_costs(*triples, block=block, backend=backend)
        for (pol, dyn, cost), g in zip(triples, got):
            ref = expected_cost(*forward_pass(pol, dyn), cost)[0]
            assert g.shape == (pol.M,) and torch.allclose(g, ref, rtol=1e-12, atol=0), (backend, block)
