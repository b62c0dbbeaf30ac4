"""bench.batch prints its three arms with their ratios; bench.batch_agreement pairs two batches'
runs by folder and computes what it reports from the metrics (no timing is asserted)."""
import csv

import pytest

from bench import batch, batch_agreement


def test_bench_batch_prints_every_arm_and_its_ratio(capsys):
    rc = batch.main(["--seeds", "0", "--variants", "mdgps,dmdgps", "--iterations", "2", "--overrides", "horizon=30",
                     "samples=3", "task.policy.iterations=30"])
    out = capsys.readouterr().out
    assert rc == 0
    head = next(line for line in out.splitlines() if line.startswith("phase"))
    assert all(a in head for a in ("alone", "batch each", "batch stacked", "batch stacked / alone"))
    assert "(S = 2 runs)" in out and "device=cpu" in out
    total = next(line for line in out.splitlines() if line.startswith("total")).split()
    assert len(total) == 6 and all(float(v) > 0 for v in total[1:])


def _write(d, name, dists, safe):
    run = d / name
    run.mkdir(parents=True)
    with open(run / "metrics.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, ["iteration", "final_dist_train", "safe_cost_total"])
        w.writeheader()
        for i, (x, s) in enumerate(zip(dists, safe)):
            w.writerow({"iteration": i, "final_dist_train": x, "safe_cost_total": s})


def test_batch_agreement_pairs_runs_and_counts_never_as_slow(tmp_path, capsys):
    a, b = tmp_path / "a", tmp_path / "b"
    _write(a, "s0", [0.9, 0.2, 0.08, 0.04], [1, 1, 1, 1])
    _write(a, "s1", [0.9, 0.3, 0.2, 0.2], [2, 2, 2, 2])  # never below 0.10 m: counts as 4
    _write(b, "s0", [0.9, 0.09, 0.04, 0.04], [1, 1, 1, 1])
    _write(b, "s1", [0.9, 0.3, 0.09, 0.04], [2, 2, 2, 4])
    _write(b, "only_b", [0.9, 0.9, 0.9, 0.9], [0, 0, 0, 0])  # unpaired: left out
    assert batch_agreement.main([str(a), str(b), "--out", str(tmp_path / "out.md")]) == 0
    text = (tmp_path / "out.md").read_text()
    assert "2 paired runs" in text and "only_b" not in text
    row = next(line for line in text.splitlines() if line.startswith("| to 0.10 m |"))
    # each: 2 and 4 (never) -> mean 3; stacked: 1 and 2 -> mean 1.5; difference -1.5
    assert "| 3 | 1.5 |" in row and "-1.5" in row
    assert "| s1 | 4 / 2 |" in text
    with pytest.raises(SystemExit):
        batch_agreement.main([str(a), str(tmp_path / "a" / "s0")])
