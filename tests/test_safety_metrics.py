"""The iteration-3 mechanism's columns (dgps.algo.metrics.safety_metrics, algo.safety_metrics) on a
hand-built batch whose answers are worked out below, and in the loop."""
import csv
import math

import pytest
import torch

from dgps.algo.metrics import safety_metrics
from dgps.task.sampling import SampleBatch

DT = torch.float64


def _batch():
    """Two conditions of three samples, T = 4, planar3's cost (d_safe 0.15, obstacle radius 0.05,
    w6 2e3 at t < 3, w3 2e6 at t = 3). o = ee - obstacle centre:
    - condition 0: sample 1 inside the obstacle at t = 1 (o = (0.01, 0): d = -0.04, hinge 0.19) and
      the costliest; sample 2 unsafe but outside (o = (0, 0.1) at t = 2: d = 0.05, hinge 0.10);
    - condition 1: sample 0 the costliest and safe; sample 2 inside the per-axis band at every step
      (o = (0.5, 0.05): |o_y| < 0.1061, 0.5 m from the obstacle: no signed-distance hinge) except at
      t = 1, where it passes near the obstacle (o = (0, 0.12): d = 0.07, hinge 0.08)."""
    from dgps.config import compose
    from dgps.task.cost import ReachingCost, StateLayout

    lay = StateLayout(3, True)
    cost_model = ReachingCost(compose(["task=planar3"]).task.cost, lay, 0.05, 0.4)
    M, N, T = 2, 3, 4
    x = torch.zeros(M, N, T, lay.dX, dtype=DT)
    ox, oy = lay.o_pos_slice.start, lay.o_pos_slice.start + 1
    x[..., ox] = 1.0
    x[..., oy] = 1.0
    x[0, 1, 1, ox], x[0, 1, 1, oy] = 0.01, 0.0
    x[0, 2, 2, ox], x[0, 2, 2, oy] = 0.0, 0.1
    x[1, 2, :, ox], x[1, 2, :, oy] = 0.5, 0.05
    x[1, 2, 1, ox], x[1, 2, 1, oy] = 0.0, 0.12
    totals = torch.tensor([[100.0, 1000.0, 500.0], [900.0, 100.0, 200.0]], dtype=DT)
    cost = (totals / T)[..., None].expand(M, N, T).clone()
    return cost_model, SampleBatch(x, torch.zeros(M, N, T, 3, dtype=DT), cost)


def test_columns_by_hand_with_the_variant_b():
    cost_model, s = _batch()
    bad_idx = torch.tensor([[1], [0]])  # by total cost: the costliest of each condition
    m = safety_metrics(cost_model, s, bad_idx, "cost", 1)
    share0 = 0.19 * 2e3 / 1000.0  # its safe cost (one stage step) over its total
    assert m["b_safe_share_c0"] == pytest.approx(share0, rel=1e-9)
    assert m["b_safe_share_c1"] == 0.0
    assert m["b_safe_share"] == pytest.approx(share0 / 2, rel=1e-9)
    assert (m["b_touch_c0"], m["b_touch_c1"], m["n_b_touch"]) == (1, 0, 1)
    assert m["b_least_safe_frac"] == 0.5  # condition 0: b is the least safe; condition 1: sample 2 is not
    # per-axis hinge (s = 0.15 / sqrt 2 = 0.10607): condition 0 sample 1 both axes at t = 1
    # (0.10607 - 0.01) + 0.10607; sample 2 both at t = 2: 0.10607 + (0.10607 - 0.1); condition 1
    # sample 2 the y axis at three steps: 3 (0.10607 - 0.05), the x axis at t = 1: 0.10607
    s_ = 0.15 / math.sqrt(2.0)
    expect = (s_ - 0.01) + s_ + s_ + (s_ - 0.1) + 3 * (s_ - 0.05) + s_
    assert m["per_axis_hinge_total"] == pytest.approx(expect, rel=1e-9)


def test_without_b_the_columns_use_the_ranking_of_rank_by():
    """A variant without b (MDGPS): the sample b would be, by algo.rank_by."""
    cost_model, s = _batch()
    by_cost = safety_metrics(cost_model, s, None, "cost", 1)
    assert by_cost == safety_metrics(cost_model, s, torch.tensor([[1], [0]]), "cost", 1)
    by_safety = safety_metrics(cost_model, s, None, "safety", 1)
    # safety: condition 0 the same sample (the most unsafe), condition 1 sample 2 (160 of its 200)
    assert by_safety["b_safe_share_c0"] == by_cost["b_safe_share_c0"]
    assert by_safety["b_safe_share_c1"] == pytest.approx(0.08 * 2e3 / 200.0, rel=1e-9)
    assert by_safety["b_least_safe_frac"] == 1.0 and by_safety["b_touch_c1"] == 0
    two = safety_metrics(cost_model, s, None, "cost", 2)  # b of two samples: the costliest two
    assert two["b_safe_share_c0"] == pytest.approx((0.19 * 2e3 / 1000.0 + 0.10 * 2e3 / 500.0) / 2, rel=1e-9)
    assert two["b_safe_share_c1"] == pytest.approx((0.0 + 0.08 * 2e3 / 200.0) / 2, rel=1e-9)
    assert two["b_least_safe_frac"] == 1.0  # condition 1's b now holds sample 2


def test_a_condition_without_unsafe_samples_counts_b_as_least_safe():
    """No usable sample is less safe than b where all have safe cost 0 (ties count)."""
    cost_model, s = _batch()
    x = s.x.clone()
    x[1, 2] = x[1, 0]
    m = safety_metrics(cost_model, SampleBatch(x, s.u, s.cost), torch.tensor([[2], [0]]), "cost", 1)
    assert m["b_least_safe_frac"] == 0.5  # condition 0: b = sample 2 is not; condition 1: trivially


def _rows(path):
    with open(path / "metrics.csv") as fh:
        return list(csv.DictReader(fh))


def test_loop_writes_the_columns_only_when_asked(tmp_path):
    from dgps.run.runner import run
    from tests.loop_helpers import small_config

    base = ("algo=bmdgps", "algo.rank_by=safety", "iterations=1", "record=false", "figures=false")
    run(small_config(*base, "algo.safety_metrics=true"), tmp_path / "on")
    run(small_config(*base), tmp_path / "off")
    on, off = _rows(tmp_path / "on")[0], _rows(tmp_path / "off")[0]
    new = {"b_safe_share", "n_b_touch", "b_least_safe_frac", "per_axis_hinge_total"} | \
        {f"{c}_c{i}" for c in ("b_safe_share", "b_touch") for i in range(4)}
    assert new <= set(on) and not new & set(off)
    assert set(off) <= set(on)  # only added
    for k in off:
        if not k.startswith("seconds_"):
            assert on[k] == off[k], k  # the metrics do not change the run
    assert 0.0 <= float(on["b_least_safe_frac"]) <= 1.0 and int(on["n_b_touch"]) <= 4
