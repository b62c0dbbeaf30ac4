"""Learning itself, at the paper's task size (T = 500, 4 conditions, 6 samples): slow tests.

The bounds come from `bench.learning` runs over seeds 0-4 (RESULTS.md, "Learning"): they fail
when the loop stops learning, not when it learns a little slower.
- MDGPS: the global policy starts 0.6-1.3 m from the targets after the catch-up step; with the
  defaults every seed is under 0.10 m by iterations 5-9 and under 0.05 m by 5-14 (seed 0: 0.06 m
  at iteration 9, 0.044 m at 12). The bound, under 0.10 m at one of iterations 9-11 on seed 0,
  is what "the policy reaches the target" means at the issue's tolerance of 0.1 m.
- trajopt: the samples' mean final distance (exploration noise included) falls from 1.4 m to
  0.23-0.34 m by iteration 15 on seeds 0-2 and is still falling; the bound 0.5 m on seed 0
  says that it moved most of the way.
"""
import csv

import pytest

from dgps.mdgps import run
from tests.loop_helpers import small_config

PAPER_SIZE = ["horizon=500", "samples=6", "task.policy.iterations=5000", "task.policy.batch_size=128",
              "record=false", "figures=false", "progress=false"]


def _rows(tmp_path, *overrides):
    run(small_config(*overrides, base=PAPER_SIZE), tmp_path)
    with open(tmp_path / "metrics.csv") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_trajectory_optimization_brings_the_samples_to_the_targets(tmp_path):
    rows = _rows(tmp_path, "algo=trajopt", "iterations=16", "seed=0")
    d = [float(r["sample_dist_train"]) for r in rows]
    assert d[0] > 1.2  # the initial controller holds the start, far from every target
    assert min(d[-3:]) < 0.5, d


@pytest.mark.slow
def test_mdgps_global_policy_reaches_the_targets(tmp_path):
    rows = _rows(tmp_path, "algo=mdgps", "iterations=12", "seed=0")
    g = [float(r["final_dist_train"]) for r in rows]
    assert g[0] > 0.5, g
    assert min(g[-3:]) < 0.10, g
