"""The pieces the reports share: the column view of metrics rows (`dgps.run.run_io.metrics_columns`)
and the statistics over seeds (`dgps.tools.stats`)."""
import math

import numpy as np
import pytest
from scipy import stats

from dgps.run.run_io import MetricsTable, metrics_columns, read_metrics, read_metrics_columns
from dgps.tools.stats import first_iteration_below, t_half_width, t_interval


def test_columns_of_rows_built_by_hand_and_read_back(tmp_path):
    rows = [{"iteration": 0, "d": 0.5, "fallback_c0": "none"}, {"iteration": 1, "d": None, "late": 3}]
    c = metrics_columns(rows)
    assert list(c) == ["iteration", "d", "fallback_c0", "late"]  # first-seen order, every row's keys
    np.testing.assert_array_equal(c["iteration"], [0.0, 1.0])
    assert c["d"][0] == 0.5 and math.isnan(c["d"][1])  # None: an empty cell
    assert np.isnan(c["fallback_c0"]).all()  # text reads as NaN
    assert math.isnan(c["late"][0]) and c["late"][1] == 3.0  # missing from its row
    MetricsTable(tmp_path / "m.csv", rows).write()
    back = read_metrics_columns(tmp_path / "m.csv")
    assert back.keys() == c.keys()
    for k in c:
        np.testing.assert_array_equal(back[k], c[k])
    assert read_metrics_columns(tmp_path / "m.csv").keys() == metrics_columns(read_metrics(tmp_path / "m.csv")).keys()
    assert metrics_columns([]) == {}


def test_first_iteration_below_strict_or_inclusive_and_by_iteration_number():
    d = np.array([0.3, np.nan, 0.1, 0.05])
    assert first_iteration_below(d, 0.1) == 3  # strictly below: 0.1 itself is not
    assert first_iteration_below(d, 0.1, inclusive=True) == 2
    assert first_iteration_below(d, 0.1, iterations=np.array([10.0, 11.0, 12.0, 13.0]), inclusive=True) == 12
    assert first_iteration_below(d, 0.01) is None
    assert first_iteration_below([np.nan, np.nan], 1.0, inclusive=True) is None  # NaN never reaches


def test_t_interval_of_the_finite_values():
    iv = t_interval([1.0, None, 2.0, float("nan"), 4, float("inf")])
    x = np.array([1.0, 2.0, 4.0])
    lo, hi = stats.t.interval(0.95, 2, loc=x.mean(), scale=stats.sem(x))
    assert iv.n == 3 and iv.mean == pytest.approx(x.mean()) and iv.std == pytest.approx(x.std(ddof=1))
    assert (iv.lo, iv.hi) == pytest.approx((lo, hi), rel=1e-12)
    assert iv.half_width == t_half_width(iv.std, 3)
    one = t_interval([0.3])
    assert (one.n, one.mean, one.half_width, one.std, one.lo, one.hi) == (1, 0.3, None, None, None, None)
    assert t_interval([]).mean is None and t_interval([]).n == 0
    # per iteration: an array of stds gives an array of half widths
    t3 = stats.t.ppf(0.975, 3)
    np.testing.assert_allclose(t_half_width(np.array([1.0, 2.0]), 4), [t3 / 2, t3])


def test_paired_equivalence_is_two_one_sided_t_tests():
    """TOST p against scipy's one-sided one-sample t-tests of d + margin > 0 and d - margin < 0."""
    from scipy import stats as sps

    from dgps.tools.stats import paired_equivalence

    rng = np.random.default_rng(3)
    for shift in (0.0, 0.5, 1.4):
        d = rng.normal(shift, 1.0, 12)
        e = paired_equivalence(d, margin=1.0)
        p_lo = sps.ttest_1samp(d + 1.0, 0.0, alternative="greater").pvalue
        p_hi = sps.ttest_1samp(d - 1.0, 0.0, alternative="less").pvalue
        assert e["p"] == pytest.approx(max(p_lo, p_hi), rel=1e-12)
        assert e["equivalent"] == (max(p_lo, p_hi) < 0.05)
    assert paired_equivalence([1.0], margin=1.0) is None
    assert paired_equivalence([1.0, 2.0], margin=0.0) is None


def test_paired_equivalence_power_matches_monte_carlo():
    """The stated power (true difference 0) against the fraction of simulated seed sets that show
    equivalence; and the detectable difference is found by a two-sided t-test about 80 % of the time."""
    from scipy import stats as sps

    from dgps.tools.stats import paired_equivalence

    n, sd, margin = 10, 1.0, 0.9
    rng = np.random.default_rng(0)
    exact_spread = np.linspace(-1, 1, n) * sd / np.std(np.linspace(-1, 1, n), ddof=1)  # sample std = sd
    ref = paired_equivalence(exact_spread, margin)
    sims = rng.normal(0.0, sd, (4000, n))
    shown = np.mean([paired_equivalence(x, margin)["equivalent"] for x in sims])
    assert abs(shown - ref["power"]) < 0.06, (shown, ref["power"])
    hits = np.mean([sps.ttest_1samp(x, 0.0).pvalue < 0.05 for x in rng.normal(ref["detectable"], sd, (4000, n))])
    assert abs(hits - 0.8) < 0.05, hits
