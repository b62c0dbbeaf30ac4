"""dgps.eval: a trained run's saved global policy rolled out again. The noise-free rollouts are
exactly the loop's (`sample_global`, and the metrics it wrote), the noisy ones are seeded, and bad
arguments stop with one line naming the argument, exit status 2."""
import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from dgps import eval as dgps_eval
from dgps.run.run_io import write_resolved_config
from tests.loop_helpers import small_config

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(run dir, config, metrics rows) of a tiny 2-iteration run, as dgps.train would leave it."""
    from dgps.run.runner import run

    d = tmp_path_factory.mktemp("run")
    cfg = small_config("record=false", "figures=false")
    rows = run(cfg, d)
    write_resolved_config(d, cfg)
    return d, cfg, rows


def evaluate(run_dir, out, *args):
    """main() in this process; the parsed eval.json."""
    assert dgps_eval.main([str(run_dir), f"out={out}", *args]) == 0
    return json.loads((Path(out) / "eval.json").read_text())


def rollouts(result, kind):
    return [r for r in result["rollouts"] if r["rollout"] == kind]


def sample_global_of(cfg, policy_file):
    """The loop's own noise-free evaluation of a saved network: (rollouts, final distances [C])."""
    from dgps.algo.components import build
    from dgps.algo.mdgps import sample_global

    comp = build(replace(cfg, supervised_worker=False))
    comp.policy.load_state_dict(torch.load(policy_file))
    return comp, *sample_global(comp)


def test_noise_free_rollouts_are_sample_global_of_the_saved_policy(trained, tmp_path):
    d, cfg, rows = trained
    res = evaluate(d, tmp_path / "latest")
    assert res["iteration"] == 1 and res["samples"] == 0
    pol = rollouts(res, "policy")
    assert [r["condition"] for r in pol] == ["train_0", "train_1", "train_2", "train_3", "test_0"]
    assert not rollouts(res, "noisy")
    comp, ro, dist = sample_global_of(cfg, d / "checkpoints" / "policy_iter001.pt")
    assert [r["final_distance_m"] for r in pol] == dist.tolist()
    assert [r["safe_distance_cost"] for r in pol] == comp.task.cost.safe_distance_cost(ro.x).tolist()
    assert [r["touched_obstacle"] for r in pol] == (comp.task.cost.distance(ro.x) < 0).any(-1).tolist()
    # the numbers the training loop wrote for that iteration
    assert [r["final_distance_m"] for r in pol[:4]] == [rows[1][f"final_dist_c{i}"] for i in range(4)]
    assert res["splits"]["train"]["final_distance_m_mean"] == pytest.approx(rows[1]["final_dist_train"], abs=1e-15)
    assert res["splits"]["test"]["final_distance_m_mean"] == rows[1]["final_dist_test"]


def test_an_earlier_iteration_and_the_default_output_folder(trained):
    d, cfg, rows = trained
    out = d / "eval_iter000"
    assert dgps_eval.main([str(d), "iteration=0"]) == 0
    res = json.loads((out / "eval.json").read_text())
    train = [r["final_distance_m"] for r in rollouts(res, "policy")][:4]
    assert res["iteration"] == 0 and train == [rows[0][f"final_dist_c{i}"] for i in range(4)]
    assert train != [rows[1][f"final_dist_c{i}"] for i in range(4)]
    csv_rows = (out / "eval.csv").read_text().splitlines()
    assert csv_rows[0].startswith("condition,split,index,rollout,sample,final_distance_m") and len(csv_rows) == 1 + 5
    assert not (out / "eval.rrd").exists()  # the run does not record
    shutil.rmtree(out)


def test_conditions_choose_the_splits(trained, tmp_path):
    d, _, _ = trained
    both = rollouts(evaluate(d, tmp_path / "both"), "policy")
    train = rollouts(evaluate(d, tmp_path / "train", "conditions=train"), "policy")
    test = rollouts(evaluate(d, tmp_path / "test", "conditions=test"), "policy")
    assert [r["split"] for r in train] == ["train"] * 4 and [r["split"] for r in test] == ["test"]
    assert train + test == both


def test_noisy_rollouts_are_seeded_and_differ_from_the_noise_free_one(trained, tmp_path):
    d, cfg, _ = trained
    a = evaluate(d, tmp_path / "a", "samples=2")
    b = evaluate(d, tmp_path / "b", "samples=2", f"seed={cfg.seed}")  # the default seed is the run's
    other = evaluate(d, tmp_path / "c", "samples=2", "seed=7")
    only_train = evaluate(d, tmp_path / "d", "samples=2", "conditions=train")
    na, nb, nother = rollouts(a, "noisy"), rollouts(b, "noisy"), rollouts(other, "noisy")
    assert len(na) == 5 * 2 and [(r["condition"], r["sample"]) for r in na[:3]] == [
        ("train_0", 0), ("train_0", 1), ("train_1", 0)]
    assert na == nb and a["seed"] == cfg.seed
    assert [r["final_distance_m"] for r in na] != [r["final_distance_m"] for r in nother]
    # a condition's noise does not depend on which other conditions are evaluated
    assert rollouts(only_train, "noisy") == na[:8]
    # the noise moves the arm; the noise-free rollouts stay those of samples=0
    policy = {r["condition"]: r["final_distance_m"] for r in rollouts(a, "policy")}
    assert all(r["final_distance_m"] != policy[r["condition"]] for r in na)
    assert rollouts(a, "policy") == rollouts(evaluate(d, tmp_path / "e"), "policy")
    assert a["per_condition"][0]["noisy"]["n"] == 2


def test_recording_of_a_run_that_records(trained, tmp_path):
    from dgps.run.recording import read_summary

    d, cfg, _ = trained
    run = tmp_path / "run"
    shutil.copytree(d / "checkpoints", run / "checkpoints")
    write_resolved_config(run, replace(cfg, record=True))
    evaluate(run, tmp_path / "out", "samples=1", "conditions=test")
    s = read_summary(tmp_path / "out" / "eval.rrd")
    assert s["/world/test_0/policy/arm"] == ["iteration", "sim_time"]
    assert "/world/test_0/noisy_0/arm" in s and "/world/test_0/obstacle" in s
    assert not any(e.startswith("/world/train_") for e in s)


def no_checkpoints(tmp, run):
    d = tmp / "fresh"
    (d / "checkpoints").mkdir(parents=True)
    shutil.copy(run / "config_resolved.yaml", d)
    return [str(d)]


ERRORS = [
    # (id, argv(tmp_path, run dir), substrings of the one line)
    ("missing-run-dir", lambda tmp, run: [str(tmp / "nowhere")], ["run dir", "nowhere", "not a directory"]),
    ("not-a-run-dir", lambda tmp, run: [str(tmp)], ["run dir", "config_resolved.yaml"]),
    ("no-checkpoints", no_checkpoints, ["run dir", "no saved policy"]),
    ("iteration-not-saved", lambda tmp, run: [str(run), "iteration=7"], ["iteration = 7", "saved: 0, 1"]),
    ("iteration-negative", lambda tmp, run: [str(run), "iteration=-1"], ["iteration = -1", ">= 0"]),
    ("conditions-unknown", lambda tmp, run: [str(run), "conditions=val"], ["conditions = 'val'", "train, test"]),
    ("conditions-repeated", lambda tmp, run: [str(run), "conditions=train,train"], ["conditions"]),
    ("samples-negative", lambda tmp, run: [str(run), "samples=-2"], ["samples = -2", ">= 0"]),
    ("samples-not-int", lambda tmp, run: [str(run), "samples=many"], ["samples = 'many'", "integer"]),
    ("argument-unknown", lambda tmp, run: [str(run), "horizon=5"], ["'horizon=5'", "unknown argument", "samples="]),
    ("run-dir-not-given", lambda tmp, run: ["samples=1"], ["run dir", "usage"]),
]


@pytest.mark.parametrize("argv,needles", [e[1:] for e in ERRORS], ids=[e[0] for e in ERRORS])
def test_bad_arguments_stop_with_one_line(trained, tmp_path, capsys, argv, needles):
    d, _, _ = trained
    assert dgps_eval.main(argv(tmp_path, d)) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("eval error: "), err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def test_command_line_exit_status(trained):
    d, _, _ = trained
    env = dict(os.environ)
    p = subprocess.run([sys.executable, "-m", "dgps.eval", str(d), "iteration=9"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    assert [ln for ln in p.stderr.splitlines() if ln.strip()] == [
        f"eval error: iteration = 9: not saved in {d / 'checkpoints'}; saved: 0, 1"]
