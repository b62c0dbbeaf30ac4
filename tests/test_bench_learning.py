"""bench.learning's pure parts on synthetic metrics.csv files, its runner on a fake dgps.train,
and its argument checks; no training run."""
import csv
import json
import math
import re
import sys
import textwrap

import numpy as np
import pytest
from scipy import stats

from bench import learning as L
from dgps.run.run_io import read_metrics_columns
from dgps.tools.stats import first_iteration_below


def write_metrics(path, columns: dict[str, list]):
    """metrics.csv as dgps.run.run_io.MetricsTable writes it: a header, None as an empty cell."""
    path.parent.mkdir(parents=True, exist_ok=True)
    names = list(columns)
    n = max(len(v) for v in columns.values())
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for i in range(n):
            w.writerow(["" if columns[c][i] is None else columns[c][i] for c in names])
    return path


def run_table(tmp_path, name, **cols):
    n = max(len(v) for v in cols.values())
    cols = {"iteration": list(range(n)), **cols}
    cols.setdefault("seconds_iteration", [5.0] + [1.0] * (n - 1))
    return read_metrics_columns(write_metrics(tmp_path / name / "metrics.csv", cols))


def test_read_metrics_empty_cells_are_nan_and_absent_columns_are_all_nan(tmp_path):
    p = write_metrics(tmp_path / "metrics.csv", {"iteration": [0, 1, 2], "final_dist_train": [0.5, None, 0.2],
                                                 "fallback_c0": ["none", "cap", "none"]})
    t = read_metrics_columns(p)
    np.testing.assert_array_equal(t["iteration"], [0, 1, 2])
    assert t["final_dist_train"][0] == 0.5 and math.isnan(t["final_dist_train"][1])
    assert np.isnan(t["fallback_c0"]).all()  # text columns do not break the reader
    absent = L.by_iteration(t, "sample_dist_train")
    assert len(absent) == 3 and np.isnan(absent).all()


def test_iterations_to_threshold_first_index_never_and_nan_cells(tmp_path):
    t = run_table(tmp_path, "a", final_dist_train=[0.30, None, 0.09, 0.04, 0.06],
                  sample_dist_train=[0.20, 0.08, None, 0.049, 0.03])
    s = L.seed_stats(t)
    assert s["reach"]["global"] == {"0.10": 2, "0.05": 3}  # the empty cell at 1 is not "below"
    assert s["reach"]["samples"] == {"0.10": 1, "0.05": 3}
    assert s["final_dist_train"] == 0.06 and math.isnan(s["final_dist_test"])
    assert s["iterations"] == 5
    assert s["median_seconds_iteration"] == 1.0  # iteration 0 (5 s: compiling) is left out
    assert first_iteration_below(np.array([np.nan, 0.2, 0.11]), 0.10) is None
    assert first_iteration_below(np.array([0.2, 0.1, 0.0999]), 0.10) == 2  # strictly below


def test_seed_without_any_value_of_a_column_has_no_thresholds(tmp_path):
    # absent sample columns (older revisions) and an all-empty global column (no global policy)
    t = run_table(tmp_path, "b", final_dist_train=[None, None, None])
    s = L.seed_stats(t)
    assert s["reach"]["global"] is None and s["reach"]["samples"] is None
    summary = L.summarize_variant([L.RunResult(0, "ok", table=t)])
    assert summary["reached"] == {"global": None, "samples": None, "samples_every": None}


def test_every_condition_reaches_only_when_the_worst_one_does(tmp_path):
    """The trajectory-optimization goal: every training condition's samples below the threshold;
    the mean can be below while one condition is not, and an empty cell is not below."""
    t = run_table(tmp_path, "c", final_dist_train=[None] * 4, sample_dist_train=[0.3, 0.04, 0.03, 0.02],
                  sample_dist_c0=[0.5, 0.01, 0.01, 0.01], sample_dist_c1=[0.1, 0.07, None, 0.03])
    np.testing.assert_allclose(L.worst_condition_curve(t)[[0, 1, 3]], [0.5, 0.07, 0.03])
    assert math.isnan(L.worst_condition_curve(t)[2])
    s = L.seed_stats(t)
    assert s["reach"]["samples"] == {"0.10": 1, "0.05": 1}
    assert s["reach"]["samples_every"] == {"0.10": 1, "0.05": 3}
    assert L.worst_condition_curve(run_table(tmp_path, "d", final_dist_train=[0.1])) is None
    v = L.Variant("current", "fake", tmp_path, [], runs=[L.RunResult(0, "ok", table=t)])
    text = L.format_variant(v, L.summarize_variant(v.runs))
    assert re.search(r"\| every condition's samples \(max of sample_dist_c<i>\) \| +1 of 1 seeds \| +1 of 1 seeds \|", text)


def test_by_iteration_places_rows_by_their_iteration_number(tmp_path):
    p = write_metrics(tmp_path / "m.csv", {"iteration": [0, 1, 3], "final_dist_train": [0.3, 0.2, 0.04]})
    c = L.by_iteration(read_metrics_columns(p), "final_dist_train")
    assert len(c) == 4 and math.isnan(c[2]) and c[3] == 0.04
    assert first_iteration_below(c, 0.05) == 3


def test_t_interval_matches_scipy():
    vals = [0.12, 0.2, 0.41, 0.15, float("nan")]
    iv = L.seed_interval(vals)
    v = np.array(vals[:4])
    lo, hi = stats.t.interval(0.95, len(v) - 1, loc=v.mean(), scale=stats.sem(v))
    assert iv["n"] == 4 and iv["mean"] == pytest.approx(v.mean())
    assert iv["lo"] == pytest.approx(lo, rel=1e-12) and iv["hi"] == pytest.approx(hi, rel=1e-12)
    one = L.seed_interval([0.3])
    assert one["n"] == 1 and one["mean"] == 0.3 and math.isnan(one["half"])
    assert L.seed_interval([])["n"] == 0


def three_seeds(tmp_path, name="cur", fail=None):
    curves = {0: [0.5, 0.2, 0.09, 0.07, 0.06, 0.055], 1: [0.6, 0.3, 0.2, 0.08, 0.04, 0.03],
              2: [0.7, 0.6, 0.5, 0.4, 0.3, 0.25]}
    runs = []
    for seed, c in curves.items():
        if seed == fail:
            runs.append(L.RunResult(seed, "failed", returncode=1, error="Traceback ...\nRuntimeError: boom"))
            continue
        t = run_table(tmp_path / name, f"s{seed}", final_dist_train=c, final_dist_test=[x + 0.1 for x in c])
        runs.append(L.RunResult(seed, "ok", table=t, wall_seconds=12.0))
    return runs


def test_summary_counts_k_of_n_and_intervals(tmp_path):
    runs = three_seeds(tmp_path)
    s = L.summarize_variant(runs)
    assert s["reached"]["global"] == {"0.10": (2, 3), "0.05": (1, 3)}
    assert s["reached"]["samples"] is None
    assert s["per_seed"][2]["reach"]["global"] == {"0.10": None, "0.05": None}
    finals = [0.055, 0.03, 0.25]
    assert s["intervals"]["final_dist_train"]["mean"] == pytest.approx(np.mean(finals))
    lo, hi = stats.t.interval(0.95, 2, loc=np.mean(finals), scale=stats.sem(finals))
    assert s["intervals"]["final_dist_train"]["lo"] == pytest.approx(lo)
    assert s["intervals"]["final_dist_train"]["hi"] == pytest.approx(hi)
    np.testing.assert_allclose(s["curves"]["final_dist_train"]["mean"][:2], [0.6, 11 / 30])
    assert L.count_reached([None, 3, 0]) == (2, 3)


def test_printed_report_has_every_table(tmp_path):
    cur = L.Variant("current", "this tree at abc1234", tmp_path, ["algo=mdgps"], "abc1234",
                    runs=three_seeds(tmp_path, "cur"))
    base = L.Variant("baseline", "revision HEAD~1 = def5678 (temporary worktree)", tmp_path, ["algo=mdgps"],
                     "def5678", runs=three_seeds(tmp_path, "base", fail=1))
    sums = [L.summarize_variant(v.runs) for v in (cur, base)]
    text = L.format_report([cur, base], sums)
    lines = text.splitlines()
    assert "## current: this tree at abc1234" in text and "## baseline: revision HEAD~1" in text
    row2 = next(ln for ln in lines if ln.startswith("| 2 ") and "never" in ln)
    assert row2.count("never") == 2 and "0.250" in row2  # seed 2: never, final 0.250 m
    reach = [ln for ln in lines if ln.startswith("| global policy (final_dist_train)")]
    assert [[c.strip() for c in r.split("|")[2:4]] for r in reach] == [
        ["2 of 3 seeds", "1 of 3 seeds"],  # current
        ["1 of 2 seeds", "0 of 2 seeds"]]  # baseline: its seed 1 failed
    assert "failed (exit 1)" in text and "RuntimeError: boom" in text
    finals = [0.055, 0.03, 0.25]  # the current tree's final train distances: mean [t interval]
    lo, hi = stats.t.interval(0.95, 2, loc=np.mean(finals), scale=stats.sem(finals))
    assert f"| {np.mean(finals):.3f} [{lo:.3f}, {hi:.3f}] |" in text
    curve_rows = [ln.split("|")[1].strip() for ln in lines if ln.startswith("| ") and "current train" not in ln]
    assert {"0", "5"} <= set(curve_rows)
    assert "ratio = current / baseline" in text
    final_row = [ln for ln in lines if ln.startswith("| final train [m] ")][-1].split("|")  # side by side
    mb = np.median([0.055, 0.25])  # the baseline's seeds 0 and 2; current: median 0.055
    assert [c.strip() for c in final_row[2:5]] == [f"{mb:.3f}", "0.055", f"{0.055 / mb:.2f}"]
    it_row = next(ln for ln in lines if ln.startswith("| iterations to global < 0.10 m"))
    assert it_row.split("|")[2].strip() == "never"  # baseline seeds: 2 and never -> median never

    L.write_json(tmp_path / "learning.json", ["# header"], [cur, base], sums)
    doc = json.loads((tmp_path / "learning.json").read_text())  # strict JSON: NaN written as null
    assert doc["variants"][1]["runs"][1]["status"] == "failed"
    assert doc["variants"][0]["summary"]["per_seed"]["2"]["reach"]["global"]["0.10"] is None
    L.plot(tmp_path / "learning.png", [cur, base], sums, "test")
    assert (tmp_path / "learning.png").read_bytes()[:4] == b"\x89PNG"


def test_curve_iterations_every_fifth_and_the_last():
    assert L.curve_iterations(13) == [0, 5, 10, 12]
    assert L.curve_iterations(11) == [0, 5, 10]
    assert L.curve_iterations(0) == []


def test_merge_overrides_replaces_keys_of_the_baseline():
    assert L.merge_overrides(["algo=mdgps", "iterations=25"], ["algo=dmdgps", "+x=1"]) == \
        ["iterations=25", "algo=dmdgps", "+x=1"]
    assert L.merge_overrides(["algo=mdgps"], []) == ["algo=mdgps"]


@pytest.mark.parametrize("argv, message", [
    (["--seeds", "0,x"], "--seeds: 'x' is not a seed"),
    (["--jobs", "0"], "--jobs: must be >= 1"),
    (["--", "seed=3"], "'seed' is set by the benchmark itself"),
    (["--", "algo"], "'algo' is not a Hydra override of the form key=value"),
    (["--label", "a/b"], "--label"),
    (["--reuse"], "--reuse: needs --out"),
])
def test_cli_rejects_bad_arguments_with_a_clear_message(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        L.main(argv)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_cli_accepts_overrides_after_double_dash():
    a = L.parse_args(["--seeds", "0-2,5", "--baseline-overrides", "algo=dmdgps pipeline=false",
                      "--", "algo=mdgps", "iterations=25"])
    assert a.seed_list == [0, 1, 2, 5] and a.overrides == ["algo=mdgps", "iterations=25"]
    assert a.baseline_list == ["algo=dmdgps", "pipeline=false"]


FAKE_TRAIN = textwrap.dedent('''
    """A stand-in for dgps.train: metrics.csv of `iterations` rows, its environment and run times."""
    import json, os, sys, time
    args = dict(a.split("=", 1) for a in sys.argv[1:])
    d = args["hydra.run.dir"]
    os.makedirs(d, exist_ok=True)
    t0 = time.time()
    if args["seed"] == "99":
        print("Traceback (most recent call last):\\nValueError: fake failure", file=sys.stderr)
        sys.exit(3)
    time.sleep(0.4)
    n = int(args.get("iterations", 4))
    with open(os.path.join(d, "metrics.csv"), "w") as fh:
        fh.write("iteration,final_dist_train,seconds_iteration\\n")
        for k in range(n):
            fh.write(f"{k},{0.2 / (k + 1)},1.0\\n")
    with open(os.path.join(d, "fake.json"), "w") as fh:
        json.dump({"env": {k: os.environ.get(k) for k in ("WARP_CACHE_PATH", "PYTHONPATH", "PYTHONHASHSEED")},
                   "cwd": os.getcwd(), "argv": sys.argv[1:], "t0": t0, "t1": time.time()}, fh)
''')


def fake_tree(tmp_path):
    tree = tmp_path / "tree"
    (tree / "dgps").mkdir(parents=True)
    (tree / "dgps" / "__init__.py").write_text("")
    (tree / "dgps" / "train.py").write_text(FAKE_TRAIN)
    return tree


def test_runner_parallel_jobs_never_share_a_warp_cache_and_failures_are_reported(tmp_path):
    tree = fake_tree(tmp_path)
    a = L.Variant("current", "fake", tree, ["iterations=4"])
    b = L.Variant("baseline", "fake", tree, ["iterations=4", "x=1"])
    out = tmp_path / "out"
    jobs = L.interleave([a, b], [0, 1, 99], out)
    assert [(j.variant.name, j.seed) for j in jobs] == [
        ("current", 0), ("baseline", 0), ("baseline", 1), ("current", 1), ("current", 99), ("baseline", 99)]
    runner = L.Runner(2, tmp_path / "cache")
    res = runner.run(jobs, {"current": 4, "baseline": 4}, reuse=False, progress=False)
    assert [r.status for r in res] == ["ok"] * 4 + ["failed"] * 2
    assert res[4].returncode == 3 and "ValueError: fake failure" in res[4].error
    info = [json.loads((j.run_dir / "fake.json").read_text()) for j in jobs[:4]]
    caches = {i["env"]["WARP_CACHE_PATH"] for i in info}
    assert caches <= {str(tmp_path / "cache" / "learning_job0"), str(tmp_path / "cache" / "learning_job1")}
    for i in info:
        assert i["env"]["PYTHONHASHSEED"] == "0" and i["env"]["PYTHONPATH"] == str(tree) and i["cwd"] == str(tree)
        assert "record=false" in i["argv"] and "progress=false" in i["argv"] and "figures=false" in i["argv"]
    overlaps = [(x, y) for n, x in enumerate(info) for y in info[n + 1:] if x["t0"] < y["t1"] and y["t0"] < x["t1"]]
    assert overlaps, "two jobs should have run at once"
    assert all(x["env"]["WARP_CACHE_PATH"] != y["env"]["WARP_CACHE_PATH"] for x, y in overlaps)
    assert L.seed_stats(res[0].table)["reach"]["global"] == {"0.10": 2, "0.05": None}  # 0.2 / (k + 1)

    # --reuse keeps the complete runs (their files untouched) and reruns the rest
    stamp = (jobs[0].run_dir / "fake.json").stat().st_mtime_ns
    again = L.Runner(1, tmp_path / "cache").run(jobs[:2], {"current": 4, "baseline": 5}, reuse=True, progress=False)
    assert again[0].status == "reused" and (jobs[0].run_dir / "fake.json").stat().st_mtime_ns == stamp
    assert again[1].status == "ok"  # 4 rows < the 5 requested: run afresh


def test_reuse_needs_the_same_overrides(tmp_path):
    v = L.Variant("current", "x", tmp_path, ["iterations=2"])
    job = L.Job(v, 0, tmp_path / "current" / "s0")
    write_metrics(job.run_dir / "metrics.csv", {"iteration": [0, 1], "final_dist_train": [0.3, 0.2]})
    assert L.reusable(job, 2) is not None
    assert L.reusable(job, 3) is None
    (job.run_dir / L.RECORD).write_text(json.dumps({**job.record(), "overrides": ["iterations=2", "algo=x"]}))
    assert L.reusable(job, 2) is None


def test_module_runs_as_a_script_and_rejects_a_bad_argument():
    import subprocess

    p = subprocess.run([sys.executable, "-m", "bench.learning", "--seeds", "1-0"], capture_output=True,
                       text=True, cwd=str(L.ROOT))
    assert p.returncode == 2 and "--seeds: '1-0': empty range" in p.stderr
