"""Learning itself, at the paper's task size (T = 500, 4 conditions, 6 samples): slow tests.

The bounds come from `bench.learning` runs over seeds 0-4 (RESULTS.md, "Learning"): they fail
when the loop stops learning, not when it learns a little slower.
- MDGPS: the global policy starts 0.6-1.3 m from the targets after the catch-up step; with the
  defaults every seed is under 0.10 m by iterations 5-9 and under 0.05 m by 5-14 (seed 0: 0.06 m
  at iteration 9, 0.044 m at 12). The bound, under 0.10 m at one of iterations 9-11 on seed 0,
  is what "the policy reaches the target" means at the issue's tolerance of 0.1 m.
- trajopt: every training condition's samples (exploration noise included) are within 0.05 m by
  iterations 8-14 on seeds 0-4 (seed 2: 0.045 m at iteration 8, 0.022-0.033 m at 10-12). The
  bound, every condition under 0.05 m at one of iterations 10-12 on seed 2, fails when a
  condition's local controller stops reaching its target (as with the task's own final-step
  weights: 0.06-0.69 m for one condition of most seeds).
- arm7 MDGPS (rotation features "matrix", eq. 13 weights capped at twice the median: the arm7
  defaults): under 0.05 m by iteration 50 on seeds 0, 1 and 2 (RESULTS.md, "The 7-DoF arm");
  seed 2 from 0.35 m at iteration 4 to 0.046 m at 15 and 0.021 m at 19. The bound, under 0.05 m
  at one of iterations 17-19 on seed 2, fails with the rotation vectors (seed 2: 0.090 m at 19).
"""
import csv

import pytest

from dgps.run.runner import run
from tests.loop_helpers import small_config

PAPER_SIZE = ["horizon=500", "samples=6", "task.policy.iterations=5000", "task.policy.batch_size=128",
              "record=false", "figures=false", "progress=false"]


def _rows(tmp_path, *overrides):
    run(small_config(*overrides, base=PAPER_SIZE), tmp_path)
    with open(tmp_path / "metrics.csv") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_trajectory_optimization_brings_every_condition_to_its_target(tmp_path):
    rows = _rows(tmp_path, "algo=trajopt", "iterations=13", "seed=2")
    worst = [max(float(v) for k, v in r.items() if k.startswith("sample_dist_c")) for r in rows]
    assert worst[0] > 1.2  # the initial controller holds the start, far from every target
    assert min(worst[-3:]) < 0.05, worst


@pytest.mark.slow
def test_mdgps_global_policy_reaches_the_targets(tmp_path):
    rows = _rows(tmp_path, "algo=mdgps", "iterations=12", "seed=0")
    g = [float(r["final_dist_train"]) for r in rows]
    assert g[0] > 0.5, g
    assert min(g[-3:]) < 0.10, g


@pytest.mark.slow
def test_arm7_mdgps_global_policy_reaches_the_targets(tmp_path):
    rows = _rows(tmp_path, "task=arm7", "algo=mdgps", "iterations=20", "seed=2")
    g = [float(r["final_dist_train"]) for r in rows]
    assert g[0] > 0.3, g
    assert min(g[-3:]) < 0.05, g
