"""Per-run figures (dgps.run.run_figures): titles, labelled axes, readable scales, the dualist panel."""
import csv

import matplotlib.pyplot as plt
import numpy as np
import pytest

from dgps.run.run_figures import DUALIST_FRACTIONS, plot_run, run_figures, run_title

ITERS = 12


def _rows(dualist=False, spike=True, conds=3):
    rows = []
    for k in range(ITERS):
        r = {"iteration": float(k), "final_dist_train": 1.2 * 0.6 ** k, "final_dist_test": 1.2 * 0.7 ** k,
             "sample_dist_train": 1.3 * 0.65 ** k, "mean_sample_cost": 1e5 * 0.5 ** k + 10.0,
             "safe_cost_total": 0.0 if k % 2 else 0.3, "supervised_loss": 0.004 * 0.8 ** k}
        for c in range(conds):
            eps = 40.0 * 0.9 ** k
            r.update({f"eps_c{c}": eps, f"kl_prior_c{c}": eps * (500.0 if spike and k == 5 else 0.9 + 0.02 * c),
                      f"kl_good_c{c}": 1500.0 * 0.7 ** k, f"kl_bad_c{c}": 2300.0, f"omega_c{c}": 0.1 * (k % 3),
                      f"nu_c{c}": 2.0 * (c % 2), f"step_mult_c{c}": 2.0 ** (k % 4 - 2), f"status_c{c}": "capped",
                      f"fallback_c{c}": 0.0})
        if dualist:
            r.update({k_: (k % 5) / 4 for k_, _ in DUALIST_FRACTIONS})
        rows.append(r)
    return rows


def _write_run(d, rows):
    d.mkdir(parents=True, exist_ok=True)
    with open(d / "metrics.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def _panels(fig):
    return {a.get_title(): a for a in fig.axes if a.get_visible()}


@pytest.fixture
def figs():
    out = run_figures(_rows(dualist=True), "planar3 dmdgps fitted seed 3")
    yield out
    for f in out.values():
        plt.close(f)


def test_every_panel_is_titled_labelled_and_has_tick_labels(figs):
    assert set(figs) == {"learning", "constraints"}
    for fig in figs.values():
        fig.canvas.draw()
        assert "planar3 dmdgps fitted seed 3" in fig.get_suptitle()
        panels = _panels(fig)
        assert len(panels) >= 4 and all(panels)  # every visible panel has a (distinct) title
        for title, ax in panels.items():
            assert ax.get_xlabel() == "iteration", title
            assert ax.get_ylabel(), title
            assert ax.get_yscale() in ("linear", "log"), title  # never symlog
            labels = [t.get_text() for t in ax.get_yticklabels() + ax.get_yticklabels(minor=True) if t.get_text()]
            assert len(labels) >= 2, (title, labels)
            assert [t.get_text() for t in ax.get_xticklabels() if t.get_text()], title
            leg = ax.get_legend()
            if leg is not None:
                assert all(t.get_fontsize() >= 8 for t in leg.get_texts()), title
    learning = _panels(figs["learning"])
    assert "[m]" in learning["Distance to the target at the last step"].get_ylabel()
    for leg in figs["constraints"].legends:  # the figure-level legend of the conditions
        assert [t.get_text() for t in leg.get_texts()] == ["condition 0", "condition 1", "condition 2"]
        assert all(t.get_fontsize() >= 8 for t in leg.get_texts())


def test_log_axis_where_positive_values_span_decades(figs):
    learning = _panels(figs["learning"])
    assert learning["Distance to the target at the last step"].get_yscale() == "log"
    assert learning["Mean cost of the samples"].get_yscale() == "log"
    assert learning["Safe-distance cost of the samples (total)"].get_yscale() == "linear"  # has zeros
    cons = _panels(figs["constraints"])
    assert cons["Dualist multipliers"].get_yscale() == "linear"  # has zeros
    assert cons["KL to the good and bad sample fits"].get_yscale() == "log"


def test_kl_over_eps_spike_goes_on_a_log_axis():
    with_spike = run_figures(_rows(spike=True))
    without = run_figures(_rows(spike=False))
    key = "KL to the previous controller, over its bound"
    ax = _panels(with_spike["constraints"])[key]
    assert ax.get_yscale() == "log"
    ratio = np.concatenate([ln.get_ydata() for ln in ax.get_lines() if len(ln.get_ydata()) == ITERS])
    assert np.nanmax(ratio) == pytest.approx(500.0)
    assert _panels(without["constraints"])[key].get_yscale() == "linear"
    for f in [*with_spike.values(), *without.values()]:
        plt.close(f)


def test_dualist_panel_only_when_the_columns_exist(figs):
    title = "Dualist constraints: active / met / capped"
    ax = _panels(figs["constraints"])[title]
    assert ax.get_ylabel() == "fraction of conditions"
    assert [t.get_text() for t in ax.get_legend().get_texts()] == [lab for _, lab in DUALIST_FRACTIONS]
    lo, hi = ax.get_ylim()
    assert lo < 0 < 1 < hi
    older = run_figures(_rows(dualist=False))
    assert title not in _panels(older["constraints"])
    for f in older.values():
        plt.close(f)


def test_plot_run_writes_the_files_and_titles_them_from_the_config(tmp_path):
    run = tmp_path / "2026-01-01_12-00-00"
    _write_run(run, _rows())
    (run / "config_resolved.yaml").write_text("task:\n  name: arm7\nalgo:\n  name: bmdgps\nseed: 4\n")
    assert run_title(run) == "arm7 bmdgps seed 4"
    paths = plot_run(run)
    assert [p.name for p in paths] == ["learning.png", "constraints.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)
    assert run_title(tmp_path / "nowhere") == "nowhere"


def test_missing_columns_leave_a_note_not_an_error(tmp_path):
    rows = [{"iteration": 0.0, "safe_cost_total": 1.0}, {"iteration": 1.0, "safe_cost_total": 2.0}]
    figs = run_figures(rows, "x")
    texts = [t.get_text() for a in figs["learning"].axes for t in a.texts]
    assert any("mean_sample_cost" in t for t in texts)
    for f in figs.values():
        plt.close(f)
    _write_run(tmp_path / "r", rows)
    assert len(plot_run(tmp_path / "r", "x")) == 2
