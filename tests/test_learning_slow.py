"""Learning itself, at the paper's task size (T = 500, 4 conditions, 6 samples): slow tests.

The bounds come from bench.learning runs at this commit (RESULTS.md, "Learning"): they fail when
the loop stops learning, not when it learns a little slower.
- trajopt: the samples' mean final distance falls from 1.4 m to 0.10 m by iteration 15 on seed 0
  (0.41 and 0.22 m on seeds 1 and 2); the bound 0.35 m on seed 0 is 3.5 times that.
- MDGPS: the global policy starts at 1.1 m after the catch-up step and is at 0.4-0.5 m by
  iterations 16-20 on seed 0 (0.82 m with `preset=paper`); the bound 0.8 m says that it moved
  most of the way, not that it reached the target (it does not yet: RESULTS.md, "Learning").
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
    assert min(d[-3:]) < 0.35, d


@pytest.mark.slow
def test_mdgps_global_policy_moves_towards_the_targets(tmp_path):
    rows = _rows(tmp_path, "algo=mdgps", "iterations=21", "seed=0")
    g = [float(r["final_dist_train"]) for r in rows]
    assert g[0] > 0.9, g
    assert min(g[-5:]) < 0.8, g
