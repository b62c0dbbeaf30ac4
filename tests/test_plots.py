"""dgps.tools.sweep_report on a synthetic sweep whose answers are worked out by hand below."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from scipy import stats

from dgps.tools import sweep_report as plots

T975_DF1 = 12.706204736  # Student-t 97.5 % quantiles from tables
T975_DF2 = 4.302652730

# final_dist_train per seed for MDGPS: first <= 0.1 at iteration 3 (equality), 2, never.
MDGPS_DIST = {0: [1.0, 0.5, 0.2, 0.1, 0.05], 1: [1.0, 0.5, 0.08, 0.09, 0.07],
              2: [1.0, 0.5, 0.3, 0.2, 0.15]}
MDGPS_TEST = {0: [1.1, 0.6, 0.3, 0.2, 0.09], 1: [1.1, 0.6, 0.3, 0.2, 0.12],
              2: [1.1, 0.09, 0.3, 0.2, 0.11]}
DMDGPS_LAST = {0: 0.06, 1: 0.05, 2: 0.19}  # D - M final distance: +0.01, -0.02, +0.04


def _write_run(root, num, task, algo, dyn, seed, rows, *, safe, touch, dist, test, secs,
               drop_worst=0, samples=6, bounds=None, factors=None, extra=None, kl_tol=None):
    d = root / f"{num}_{task}_{algo}_{dyn}_s{seed}"
    d.mkdir(parents=True)
    b = "" if bounds is None else f"  dualist_bounds: {bounds}\n"
    if kl_tol is not None:
        b += f"  kl_tol: {kl_tol}\n"
    if factors is not None:  # (chi_rel, xi_rel)
        b += f"  chi_rel: {factors[0]}\n  xi_rel: {factors[1]}\n"
    (d / "config_resolved.yaml").write_text(
        f"task:\n  name: {task}\nalgo:\n  name: {algo}\n  drop_worst: {drop_worst}\n{b}"
        f"dynamics:\n  kind: {dyn}\nseed: {seed}\nsamples: {samples}\niterations: 5\n")
    extra = extra or {}
    with open(d / "metrics.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["iteration", "safe_cost_total", "n_touch", "final_dist_train",
                    "final_dist_test", "fallback_c0", "seconds_iteration", *extra])
        for i in range(rows):
            w.writerow([i, safe[i], touch[i], dist[i], test[i], "none", secs[i], *(v[i] for v in extra.values())])


def _make_sweep(root):
    num = 0
    for seed in range(3):
        common = dict(touch=[seed, 1, 0, 0, 0], dist=MDGPS_DIST[seed], test=MDGPS_TEST[seed])
        _write_run(root, num, "planar3", "mdgps", "fitted", seed, 5, safe=[seed + 1.0] * 5,
                   secs=[10, 12, 14, 16, 18], **common)
        _write_run(root, num + 1, "planar3", "mdgps_drop_worst", "fitted", seed, 5,
                   safe=[seed + 2.0] * 5, secs=[1] * 5, drop_worst=1, **common)
        d_dist = MDGPS_DIST[seed][:4] + [DMDGPS_LAST[seed]]
        _write_run(root, num + 2, "planar3", "dmdgps", "fitted", seed, 5,
                   safe=[0.5 * (seed + 1)] * 5, touch=[0] * 5, dist=d_dist,
                   test=MDGPS_TEST[seed], secs=[20] * 5)
        # seed 2 of B-MDGPS was killed after 3 iterations
        _write_run(root, num + 3, "planar3", "bmdgps", "fitted", seed, 3 if seed == 2 else 5,
                   safe=[0.1 * (seed + 1)] * 5, secs=[2] * 5, **common)
        num += 4
    for seed in range(2):
        _write_run(root, num, "planar3", "dmdgps", "analytic", seed, 5,
                   safe=[0.3 * (seed + 1)] * 5, touch=[0] * 5, dist=MDGPS_DIST[seed],
                   test=MDGPS_TEST[seed], secs=[5] * 5)
        num += 1
    _write_run(root, num, "arm7", "mdgps", "fitted", 0, 5, safe=[2.0] * 5, touch=[1] * 5,
               dist=MDGPS_DIST[0], test=MDGPS_TEST[0], secs=[3] * 5)
    # a run with a header and no rows: excluded, and does not join the MDGPS group
    _write_run(root, num + 1, "planar3", "mdgps", "fitted", 9, 0, safe=[], touch=[], dist=[],
               test=[], secs=[])


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    _make_sweep(root)
    return root


@pytest.fixture(scope="module")
def summary(sweep):
    plots.summarize(sweep)
    return json.loads((sweep / "figures" / "summary.json").read_text())


def test_groups_and_names(summary):
    assert set(summary["groups"]) == {
        "planar3 | MDGPS | fitted", "planar3 | B-MDGPS | fitted", "planar3 | D-MDGPS | fitted",
        "planar3 | MDGPS no 1/6 worst | fitted", "planar3 | D-MDGPS | analytic",
        "arm7 | MDGPS | fitted"}
    assert summary["n_runs"] == 15  # 3 x 4 + 2 analytic + 1 arm7; the empty run excluded
    assert len(summary["excluded_runs"]) == 1 and "no rows" in summary["excluded_runs"][0]["reason"]
    g = summary["groups"]["planar3 | MDGPS | fitted"]
    assert g["seeds"] == [0, 1, 2] and g["n_seeds"] == 3 and g["n_iterations"] == 5


def test_means_and_t_interval(summary):
    m = summary["groups"]["planar3 | MDGPS | fitted"]["metrics"]
    cum = m["cum_safe_cost"]  # 5, 10, 15: mean 10, s = 5
    assert cum["values"] == [5.0, 10.0, 15.0]
    assert cum["mean"] == pytest.approx(10.0)
    hw = T975_DF2 * 5.0 / math.sqrt(3)
    assert cum["half_width"] == pytest.approx(hw, rel=1e-8)
    assert cum["ci95"] == pytest.approx([10.0 - hw, 10.0 + hw], rel=1e-8)
    assert m["n_touch_total"]["values"] == [1.0, 2.0, 3.0]
    assert m["n_touch_total"]["mean"] == pytest.approx(2.0)
    assert m["final_dist_train"]["mean"] == pytest.approx((0.05 + 0.07 + 0.15) / 3)
    assert m["final_dist_test"]["values"] == pytest.approx([0.09, 0.12, 0.11])
    sec = m["seconds_per_iteration"]
    assert sec["mean"] == pytest.approx(14.0) and sec["half_width"] == pytest.approx(0.0, abs=1e-12)


def test_first_iteration_within_threshold(summary):
    m = summary["groups"]["planar3 | MDGPS | fitted"]["metrics"]
    tr = m["iters_to_0.1_train"]
    assert tr["values"] == [3, 2, None]  # 0.1 itself counts; seed 2 never gets there
    assert tr["n_never_reached"] == 1 and tr["n"] == 2
    assert tr["mean"] == pytest.approx(2.5)
    assert tr["half_width"] == pytest.approx(T975_DF1 * math.sqrt(0.5) / math.sqrt(2), rel=1e-8)
    te = m["iters_to_0.1_test"]
    assert te["values"] == [4, None, 1] and te["n_never_reached"] == 1


def test_incomplete_run_cuts_group(summary, sweep, tmp_path):
    g = summary["groups"]["planar3 | B-MDGPS | fitted"]
    assert g["n_iterations"] == 3 and g["max_iterations"] == 5
    assert [(t["seed"], t["n_rows"]) for t in g["truncated_runs"]] == [(2, 3)]
    # cut to 3 iterations: 0.1*(s+1)*3
    assert g["metrics"]["cum_safe_cost"]["values"] == pytest.approx([0.3, 0.6, 0.9])
    # final distance is read at the last common row (iteration 2)
    assert g["metrics"]["final_dist_train"]["values"] == pytest.approx([0.2, 0.08, 0.3])
    s = plots.summarize(sweep, out=tmp_path / "drop", drop_incomplete=True, figures=False)
    g2 = s["groups"]["planar3 | B-MDGPS | fitted"]
    assert g2["seeds"] == [0, 1] and g2["n_iterations"] == 5
    assert g2["metrics"]["cum_safe_cost"]["mean"] == pytest.approx(0.75)


def test_single_seed_has_no_interval(summary):
    cum = summary["groups"]["arm7 | MDGPS | fitted"]["metrics"]["cum_safe_cost"]
    assert cum["mean"] == pytest.approx(10.0) and cum["ci95"] is None and cum["half_width"] is None


def test_paired_dmdgps_vs_mdgps(summary):
    (p,) = [q for q in summary["paired"] if q["b"] == "MDGPS" and q["a"] == "D-MDGPS"]
    assert (p["task"], p["dynamics"], p["a"], p["b"]) == ("planar3", "fitted", "D-MDGPS", "MDGPS")
    assert p["seeds"] == [0, 1, 2]
    c = p["cum_safe_cost"]
    assert c["differences"] == pytest.approx([-2.5, -5.0, -7.5])
    assert c["mean_difference"] == pytest.approx(-5.0)
    # by hand: t = -5 / (2.5 / sqrt 3), two-sided, 2 degrees of freedom
    assert c["t_pvalue"] == pytest.approx(2 * stats.t.sf(5 / (2.5 / math.sqrt(3)), 2), rel=1e-8)
    assert c["t_pvalue"] == pytest.approx(
        stats.ttest_rel([2.5, 5.0, 7.5], [5.0, 10.0, 15.0]).pvalue, rel=1e-10)
    # bootstrap of 3 values: the extreme means -7.5 and -2.5 each have probability 1/27 > 2.5 %,
    # so the percentile interval is exactly [min, max]
    assert c["bootstrap_ci95"] == pytest.approx([-7.5, -2.5])
    f = p["final_dist_train"]
    assert f["differences"] == pytest.approx([0.01, -0.02, 0.04])
    assert f["t_pvalue"] == pytest.approx(2 * stats.t.sf(0.01 / (0.03 / math.sqrt(3)), 2), rel=1e-6)
    assert f["bootstrap_ci95"] == pytest.approx([-0.02, 0.04])  # same argument


def test_paired_iterations_to_threshold_count_never_as_the_run_length(summary):
    (p,) = [q for q in summary["paired"] if q["b"] == "MDGPS" and q["a"] == "D-MDGPS"]
    # 0.1 m: MDGPS at 3, 2, never; D-MDGPS shares the first four rows, hence the same
    c = p["iters_to_0.1_train_censored"]
    assert c["b"] == [3, 2, 5] and c["a"] == [3, 2, 5]
    assert c["mean_difference"] == 0 and c["t_pvalue"] is None  # no spread, no test
    # 0.05 m: MDGPS at 4 (0.05 itself counts), never, never; D-MDGPS never (0.06), 4, never
    c = p["iters_to_0.05_train_censored"]
    assert c["b"] == [4, 5, 5] and c["a"] == [5, 4, 5]
    assert c["differences"] == [1, -1, 0] and c["mean_difference"] == pytest.approx(0.0)
    assert c["t_pvalue"] == pytest.approx(1.0)


def test_paired_analytic_vs_fitted_dynamics(summary):
    (p,) = [q for q in summary["paired"] if q["dynamics"] == "analytic - fitted"]
    assert (p["a"], p["b"], p["seeds"]) == ("D-MDGPS analytic", "D-MDGPS fitted", [0, 1])
    # cumulative safe cost: analytic 5 x 0.3 (seed + 1), fitted 5 x 0.5 (seed + 1)
    assert p["cum_safe_cost"]["differences"] == pytest.approx([-1.0, -2.0])
    assert p["cum_safe_cost"]["mean_difference"] == pytest.approx(-1.5)


def test_figures_written(summary, sweep):
    fig_dir = sweep / "figures"
    expected = {"fig2_drop_worst_planar3.png", "fig3_safe_cost_planar3.png",
                "fig4_final_distance_planar3.png", "fig6_safe_cost_arm7.png",
                "fig7_final_distance_arm7.png", "fitted_vs_analytic_planar3.png",
                "fig3_safe_cost_planar3_analytic.png", "fig4_final_distance_planar3_analytic.png",
                "paired_planar3.png"}  # per-seed differences from MDGPS, where a variant shares its seeds
    assert set(summary["figures"]) == expected
    for name in expected:
        path = fig_dir / name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert path.stat().st_size < 400_000
    assert any("drop_worst_arm7" in s for s in summary["figures_skipped"])
    assert (fig_dir / "summary.md").read_text().startswith("| task |")


def test_cli_table_and_empty_dir(sweep, tmp_path, capsys):
    assert plots.main([str(sweep), "--out", str(tmp_path / "o"), "--no-figures"]) == 0
    out = capsys.readouterr().out
    assert "| planar3 | fitted | MDGPS | 3 | 5 | 10 ± 12 |" in out
    assert "D-MDGPS - MDGPS" in out
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no runs"):
        plots.summarize(empty)
    assert plots.main([str(empty)]) == 2
    assert "no runs" in capsys.readouterr().err


def test_t_interval_against_monte_carlo():
    """The t interval covers the true mean ~95 % of the time for normal samples of size 4."""
    rng = np.random.default_rng(1)
    hits = 0
    for _ in range(2000):
        ci = plots.interval_entry(rng.normal(3.0, 2.0, size=4))["ci95"]
        hits += ci[0] <= 3.0 <= ci[1]
    assert 0.93 < hits / 2000 < 0.97


def test_folder_name_fallback_and_duplicate_seed(tmp_path):
    """Without config_resolved.yaml the identity comes from <num>_<task>_<algo>_<dyn>_s<seed>."""
    kw = dict(safe=[1.0] * 2, touch=[0] * 2, dist=[0.5, 0.05], test=[0.5, 0.5], secs=[1] * 2)
    _write_run(tmp_path, 0, "planar3", "dmdgps", "analytic", 4, 2, **kw)
    (tmp_path / "0_planar3_dmdgps_analytic_s4" / "config_resolved.yaml").unlink()
    s = plots.summarize(tmp_path, out=tmp_path / "o", figures=False)
    g = s["groups"]["planar3 | D-MDGPS | analytic"]
    assert g["seeds"] == [4] and g["metrics"]["iters_to_0.1_train"]["values"] == [1]
    _write_run(tmp_path, 1, "planar3", "dmdgps", "analytic", 4, 2, **kw)
    with pytest.raises(ValueError, match="seed"):
        plots.summarize(tmp_path, out=tmp_path / "o", figures=False)


def test_bound_schemes_are_separate_variants_with_their_activity(tmp_path):
    """D-MDGPS with algo.dualist_bounds=relative is its own group, its constraint activity is the
    mean over iterations then the interval over seeds, every variant is paired with MDGPS, and
    the peak of the safe cost is found with its iteration."""
    common = dict(touch=[0] * 4, dist=[1.0, 0.5, 0.2, 0.1], test=[1.0] * 4, secs=[1] * 4)
    met = {0: [1.0, 0.5, 0.5, 1.0], 1: [0.0, 0.5, 0.5, 0.0]}  # per-run means 0.75 and 0.25
    for seed in (0, 1):
        _write_run(tmp_path, 3 * seed, "planar3", "mdgps", "fitted", seed, 4, safe=[1, 5, 2, 1], **common)
        _write_run(tmp_path, 3 * seed + 1, "planar3", "dmdgps", "fitted", seed, 4, safe=[1, 2, 3, 1],
                   bounds="fixed", **common)
        _write_run(tmp_path, 3 * seed + 2, "planar3", "dmdgps", "fitted", seed, 4, safe=[1, 1, 1, 1],
                   bounds="relative", extra={"good_met_frac": met[seed], "good_active_frac": [1.0] * 4},
                   **common)
    s = plots.summarize(tmp_path, out=tmp_path / "out")
    assert "constraint_activity_planar3.png" in s["figures"] and "fig3_safe_cost_planar3.png" in s["figures"]
    assert set(s["groups"]) == {"planar3 | MDGPS | fitted", "planar3 | D-MDGPS | fitted",
                                "planar3 | D-MDGPS (relative bounds) | fitted"}
    act = s["groups"]["planar3 | D-MDGPS (relative bounds) | fitted"]["constraint_activity"]
    assert act["good_met_frac"]["mean"] == pytest.approx(0.5)
    assert act["good_met_frac"]["ci95"] == pytest.approx(
        [0.5 - stats.t.ppf(0.975, 1) * 0.25 * math.sqrt(2) / math.sqrt(2),
         0.5 + stats.t.ppf(0.975, 1) * 0.25 * math.sqrt(2) / math.sqrt(2)])
    assert act["good_active_frac"]["mean"] == pytest.approx(1.0)
    assert s["groups"]["planar3 | D-MDGPS | fitted"]["constraint_activity"] == {}
    pairs = {(p["a"], p["b"]) for p in s["paired"]}
    assert pairs == {("D-MDGPS", "MDGPS"), ("D-MDGPS (relative bounds)", "MDGPS")}
    m = s["groups"]["planar3 | MDGPS | fitted"]["metrics"]
    assert m["peak_safe_cost"]["mean"] == pytest.approx(5.0) and m["peak_safe_cost_iteration"]["mean"] == 1
    table = (tmp_path / "out" / "summary.md").read_text()
    assert "| planar3 | fitted | D-MDGPS (relative bounds) | " in table and "good met" in table


def test_relative_bounds_with_other_factors_are_another_variant(tmp_path):
    """Two relative-bound sweeps that differ only in chi_rel / xi_rel are two groups, each
    named by its factors, and each is paired with MDGPS."""
    common = dict(safe=[1.0] * 3, touch=[0] * 3, dist=[1.0, 0.5, 0.1], test=[1.0] * 3, secs=[1] * 3)
    for seed in (0, 1):
        _write_run(tmp_path, 3 * seed, "planar3", "mdgps", "fitted", seed, 3, **common)
        _write_run(tmp_path, 3 * seed + 1, "planar3", "bmdgps", "fitted", seed, 3, bounds="relative",
                   factors=(0.85, 1.15), **common)
        _write_run(tmp_path, 3 * seed + 2, "planar3", "bmdgps", "fitted", seed, 3, bounds="relative",
                   factors=(0.95, 1.05), **common)
    s = plots.summarize(tmp_path, out=tmp_path / "out", figures=False)
    assert set(s["groups"]) == {"planar3 | MDGPS | fitted",
                                "planar3 | B-MDGPS (relative 0.85/1.15 bounds) | fitted",
                                "planar3 | B-MDGPS (relative 0.95/1.05 bounds) | fitted"}
    assert {(p["a"], p["b"]) for p in s["paired"]} == {
        ("B-MDGPS (relative 0.85/1.15 bounds)", "MDGPS"), ("B-MDGPS (relative 0.95/1.05 bounds)", "MDGPS")}


def test_another_kl_tolerance_is_another_variant_paired_with_mdgps_at_that_tolerance(tmp_path):
    """algo.kl_tol names its variants ("tol 0.02"), and a D-MDGPS solved to 0.02 is paired with
    the MDGPS solved to 0.02, not with the default-tolerance MDGPS."""
    from dgps.lqg.dual import KL_TOL

    assert plots.KL_TOL == KL_TOL
    common = dict(safe=[1.0] * 3, touch=[0] * 3, test=[1.0] * 3, secs=[1] * 3)
    rel = dict(bounds="relative", factors=(0.95, 1.05))
    for seed in (0, 1):
        _write_run(tmp_path, 4 * seed, "planar3", "mdgps", "fitted", seed, 3, dist=[1.0, 0.5, 0.1], **common)
        _write_run(tmp_path, 4 * seed + 1, "planar3", "mdgps", "fitted", seed, 3, dist=[1.0, 0.4, 0.05],
                   kl_tol=0.02, **common)
        _write_run(tmp_path, 4 * seed + 2, "planar3", "dmdgps", "fitted", seed, 3, dist=[1.0, 0.3, 0.05],
                   kl_tol=0.02, **rel, **common)
        _write_run(tmp_path, 4 * seed + 3, "planar3", "dmdgps", "fitted", seed, 3, dist=[1.0, 0.5, 0.2],
                   **rel, **common)
    s = plots.summarize(tmp_path, out=tmp_path / "out", figures=False)
    assert set(s["groups"]) == {"planar3 | MDGPS | fitted", "planar3 | MDGPS (tol 0.02) | fitted",
                                "planar3 | D-MDGPS (relative 0.95/1.05 tol 0.02 bounds) | fitted",
                                "planar3 | D-MDGPS (relative 0.95/1.05 bounds) | fitted"}
    pairs = {(p["a"], p["b"]) for p in s["paired"]}
    assert pairs == {("D-MDGPS (relative 0.95/1.05 tol 0.02 bounds)", "MDGPS (tol 0.02)"),
                     ("D-MDGPS (relative 0.95/1.05 bounds)", "MDGPS")}


def test_safe_cost_from_iteration_3_per_group_and_paired(summary):
    """Rows with iteration >= 3 of the constant curves: MDGPS 2 (s + 1), D-MDGPS 2 * 0.5 (s + 1);
    B-MDGPS is cut to 3 rows (iterations 0-2): none."""
    m = summary["groups"]["planar3 | MDGPS | fitted"]["metrics"]["safe_cost_from_3"]
    assert m["values"] == pytest.approx([2.0, 4.0, 6.0])
    assert summary["groups"]["planar3 | B-MDGPS | fitted"]["metrics"]["safe_cost_from_3"]["values"] == [None] * 3
    (p,) = [q for q in summary["paired"] if q["b"] == "MDGPS" and q["a"] == "D-MDGPS"]
    assert p["safe_cost_from_3"]["differences"] == pytest.approx([-1.0, -2.0, -3.0])
    assert p["cum_safe_cost"]["differences"] == pytest.approx([-2.5, -5.0, -7.5])  # unchanged beside it


def _with_options(run_dir, **options):
    """Add algo options to a run's config_resolved.yaml (as the authors' options write them)."""
    cfg = run_dir / "config_resolved.yaml"
    text = cfg.read_text().replace("algo:\n", "algo:\n" + "".join(f"  {k}: {v}\n" for k, v in options.items()), 1)
    cfg.write_text(text)


def test_iteration_3_mechanism_against_mdgps(tmp_path):
    """Per seed, the variant's b at iteration 3 and the change of the safe cost from iteration 3
    to 4, minus MDGPS's; the authors' options name their own variant, and G-MDGPS is a variant."""
    common = dict(touch=[0] * 6, dist=[1.0] * 6, test=[1.0] * 6, secs=[1] * 6)
    mdgps = {0: [1, 2, 3, 8, 9, 9], 1: [1, 2, 3, 6, 8, 8], 2: [1, 2, 3, 5, 5, 5]}  # 3 -> 4: +1, +2, 0
    dual = {0: [1, 2, 3, 8, 4, 4], 1: [1, 2, 3, 6, 7, 7], 2: [1, 2, 3, 5, 2, 2]}  # 3 -> 4: -4, +1, -3
    least = {0: [0, 0, 0, 1, 1, 1], 1: [0, 0, 0, 0, 1, 1], 2: [0, 0, 0, 1, 0, 0]}
    for seed in range(3):
        _write_run(tmp_path, 3 * seed, "planar3", "mdgps", "fitted", seed, 6, safe=mdgps[seed], **common)
        _write_run(tmp_path, 3 * seed + 1, "planar3", "dmdgps", "fitted", seed, 6, safe=dual[seed],
                   bounds="authors_scaled", extra={"b_least_safe_frac": least[seed], "n_b_touch": [seed] * 6,
                                                   "b_safe_share": [0.5] * 6}, **common)
        _with_options(tmp_path / f"{3 * seed + 1}_planar3_dmdgps_fitted_s{seed}", multiplier_order="authors",
                      rank_by="safety", dual_solver="batched")
        _write_run(tmp_path, 3 * seed + 2, "planar3", "gmdgps", "fitted", seed, 6, safe=mdgps[seed], **common)
        _with_options(tmp_path / f"{3 * seed + 2}_planar3_gmdgps_fitted_s{seed}", multiplier_order="paper")
    s = plots.summarize(tmp_path, out=tmp_path / "out", figures=False)
    name = "D-MDGPS (authors_scaled bounds) [authors order, safety ranking]"
    assert set(s["groups"]) == {"planar3 | MDGPS | fitted", f"planar3 | {name} | fitted", "planar3 | G-MDGPS | fitted"}
    (e,) = [m for m in s["mechanism"] if m["a"] == name]
    assert (e["b"], e["seeds"], e["iteration"]) == ("MDGPS", [0, 1, 2], 3)
    assert e["b_at_k"]["b_least_safe_frac"] == {"values": [1.0, 0.0, 1.0], "mean": pytest.approx(2 / 3)}
    assert e["b_at_k"]["n_b_touch"]["values"] == [0.0, 1.0, 2.0]
    ch = e["next_safe_cost_change"]
    assert ch["a"] == [-4.0, 1.0, -3.0] and ch["b"] == [1.0, 2.0, 0.0]
    assert ch["differences"] == [-5.0, -1.0, -3.0] and ch["mean_difference"] == pytest.approx(-3.0)
    assert ch["n_negative"] == 3
    assert ch["t_pvalue"] == pytest.approx(stats.ttest_rel([-4, 1, -3], [1, 2, 0]).pvalue, rel=1e-10)
    assert ch["bootstrap_ci95"] == pytest.approx([-5.0, -1.0])  # three values: [min, max] (as above)
    (g,) = [m for m in s["mechanism"] if m["a"] == "G-MDGPS"]
    assert g["b_at_k"]["b_least_safe_frac"] is None and g["next_safe_cost_change"]["differences"] == [0.0] * 3
    late = s["groups"][f"planar3 | {name} | fitted"]["metrics"]["safe_cost_from_3"]["values"]
    assert late == pytest.approx([16.0, 20.0, 9.0])
    table = (tmp_path / "out" / "summary.md").read_text()
    assert f"| planar3 | fitted | {name} vs MDGPS | 3 | 0.667 | 1 | 0.5 | -3 | 3 | [-5, -1] |" in table
    assert "safe cost, iterations >= 3" in table


def test_the_authors_options_name_variants_only_where_they_act():
    assert plots.variant_name("dmdgps", 0, 6, "fixed", 0.1, {"multiplier_order": "paper", "rank_by": "cost"}) == \
        "D-MDGPS"
    assert plots.variant_name("bmdgps", 0, 6, "fixed", 0.1, {"dual_solver": "reference"}) == \
        "B-MDGPS [reference solver]"
    assert plots.variant_name("mdgps", 0, 6, "fixed", 0.1, {"rank_by": "safety"}) == "MDGPS"  # no g, no b
    assert plots.variant_name("gmdgps", 0, 6, "relative 0.9/1.1") == "G-MDGPS (relative 0.9/1.1 bounds)"


def test_baseline_variant_replaces_mdgps_in_the_pairs(summary, sweep, tmp_path):
    """--baseline: every variant is paired against the named one; MDGPS - D-MDGPS is the negative of
    D-MDGPS - MDGPS, seed by seed; an unknown name is refused with the variants listed."""
    other = plots.summarize(sweep, tmp_path / "vs_d", figures=False, baseline="D-MDGPS")
    planar = [p for p in other["paired"] if p["task"] == "planar3" and p["dynamics"] == "fitted"]
    assert planar and all(p["b"] == "D-MDGPS" for p in planar)
    (m_vs_d,) = [p for p in planar if p["a"] == "MDGPS"]
    (d_vs_m,) = [p for p in summary["paired"] if p["a"] == "D-MDGPS" and p["b"] == "MDGPS" and p["task"] == "planar3"
                 and p["dynamics"] == "fitted"]
    assert m_vs_d["cum_safe_cost"]["differences"] == pytest.approx([-d for d in d_vs_m["cum_safe_cost"]["differences"]])
    with pytest.raises(ValueError, match="--baseline: no variant 'E-MDGPS'.*D-MDGPS"):
        plots.summarize(sweep, tmp_path / "none", figures=False, baseline="E-MDGPS")
