"""S runs in one process (dgps.algo.lockstep, dgps.run.batch, dgps.batch): a run of a batch is the
run alone, bitwise with step 9 each in turn, to float32 rounding with step 9 stacked; its run
directory resumes in the batch and alone; what cannot share a batch is refused by name."""
import dataclasses
import subprocess
import sys

import pytest
import torch

from dgps.algo.condition_axis import cat_conditions, split_conditions
from dgps.algo.lockstep import check_batchable, supervised_stacked
from dgps.config import ConfigError
from dgps.lqg import LinearGaussianPolicy
from dgps.policy.network import GlobalPolicy, make_optimizer, supervised_step, supervised_steps
from dgps.policy.packed_adam import packed_adam_loop, stacked_adam_loop
from dgps.run.batch import run_batch
from dgps.run.runner import run
from dgps.task.sampling import SampleBatch
from tests.loop_helpers import small_config

QUIET = ("record=false", "figures=false", "pipeline=false")
# columns that differ by design: the batch's shared sweep count, wall times, the batch size
BY_DESIGN = ("n_passes", "batch_runs")


def _numbers(rows):
    return [{k: v for k, v in r.items() if not k.startswith("seconds") and k not in BY_DESIGN} for r in rows]


def _configs(iterations=2, variants=("mdgps", "bmdgps", "dmdgps"), seeds=(0, 1), *extra):
    return [small_config(f"algo={a}", f"seed={s}", f"iterations={iterations}", *QUIET, *extra)
            for a in variants for s in seeds]


def test_condition_axis_round_trip():
    g = torch.Generator().manual_seed(0)
    pol = [LinearGaussianPolicy(torch.randn(m, 4, 2, 3, generator=g, dtype=torch.float64),
                                torch.randn(m, 4, 2, generator=g, dtype=torch.float64),
                                torch.eye(2, dtype=torch.float64).expand(m, 4, 2, 2) * (1 + m)) for m in (2, 3)]
    sb = [SampleBatch(torch.randn(m, 2, 4, 3, generator=g), torch.randn(m, 2, 4, 2, generator=g),
                      torch.randn(m, 2, 4, generator=g)) for m in (2, 3)]
    tree = [{"policy": p, "samples": s, "none": None, "names": [f"c{i}" for i in range(p.M)], "n": 7}
            for p, s in zip(pol, sb)]
    joined = cat_conditions(tree)
    assert joined["policy"].M == 5 and joined["samples"].M == 5 and joined["names"][2] == "c0"
    assert torch.equal(joined["policy"].inv_cov[2:], pol[1].inv_cov)  # cached factors travel
    for back, orig in zip(split_conditions(joined, [2, 3]), tree):
        assert torch.equal(back["policy"].K, orig["policy"].K) and torch.equal(back["policy"].chol, orig["policy"].chol)
        assert torch.equal(back["samples"].x, orig["samples"].x)
        assert back["none"] is None and back["names"] == orig["names"] and back["n"] == 7
    with pytest.raises(ValueError, match="condition axis"):
        split_conditions(torch.zeros(4), [2, 3])


def test_a_run_of_a_batch_is_the_run_alone_bitwise(tmp_path):
    """Three variants x two seeds in one batch: every metric (but the by-design columns) and the
    final weights of each run equal the run trained alone."""
    cfgs = _configs()
    alone = [run(c, tmp_path / f"alone{i}") for i, c in enumerate(cfgs)]
    batch = run_batch(cfgs, [tmp_path / f"batch{i}" for i in range(len(cfgs))], progress=False)
    for i, (a, b) in enumerate(zip(alone, batch)):
        assert _numbers(a) == _numbers(b), f"run {i} ({cfgs[i].algo.name} seed {cfgs[i].seed})"
        assert all(r["batch_runs"] == len(cfgs) for r in b)
        wa = torch.load(tmp_path / f"alone{i}" / "checkpoints" / "policy_iter001.pt")
        wb = torch.load(tmp_path / f"batch{i}" / "checkpoints" / "policy_iter001.pt")
        assert all(torch.equal(wa[k], wb[k]) for k in wa)
    assert _numbers(batch[0]) != _numbers(batch[1])  # the seeds differ: a batch shares no noise


@pytest.mark.parametrize("dynamics", ["analytic", "numdiff"])
def test_a_batch_linearizes_every_run_in_one_call_with_the_numbers_of_each(tmp_path, dynamics):
    """With dynamics from the simulator (stateless) step 4 is one call for all runs: still the
    runs alone, bitwise."""
    cfgs = _configs(2, ("mdgps", "dmdgps"), (0, 1), f"dynamics={dynamics}")
    alone = [run(c, tmp_path / f"alone{i}") for i, c in enumerate(cfgs)]
    batch = run_batch(cfgs, [tmp_path / f"batch{i}" for i in range(len(cfgs))], progress=False)
    assert [_numbers(r) for r in batch] == [_numbers(r) for r in alone]


def test_pipelined_batch_keeps_the_numbers(tmp_path):
    """With the pipeline (iteration k+1's steps 3-4 beside steps 9-10, the Adam loop in the worker
    process) a batch is still the runs alone, bitwise, and the stacked step 9 in the worker is the
    stacked step in process, bitwise."""
    cfgs = [small_config(f"algo={a}", f"seed={s}", "iterations=3", "record=false", "figures=false")
            for a in ("mdgps", "dmdgps") for s in (0, 1)]
    assert all(c.pipeline and c.supervised_worker for c in cfgs)
    alone = [run(c, tmp_path / f"alone{i}") for i, c in enumerate(cfgs)]
    batch = run_batch(cfgs, [tmp_path / f"batch{i}" for i in range(len(cfgs))], progress=False)
    assert [_numbers(r) for r in batch] == [_numbers(r) for r in alone]
    assert all(r["seconds_background_wait"] >= 0 for r in batch[0][:-1])  # it did pipeline
    serial = [dataclasses.replace(c, pipeline=False) for c in cfgs]
    s_in = run_batch(serial, [tmp_path / f"s{i}" for i in range(len(cfgs))], supervised=supervised_stacked,
                     progress=False)
    s_worker = run_batch(cfgs, [tmp_path / f"w{i}" for i in range(len(cfgs))], supervised=supervised_stacked,
                         progress=False)
    assert [_numbers(r) for r in s_worker] == [_numbers(r) for r in s_in]


def test_batch_resumes_in_the_batch_and_alone(tmp_path):
    """A batch stopped after iteration 0 and started again equals the uninterrupted batch; one of
    its runs resumed alone by the single-run loop equals it too."""
    full = run_batch(_configs(2, ("dmdgps",)), [tmp_path / f"full{i}" for i in range(2)], progress=False)
    dirs = [tmp_path / f"part{i}" for i in range(2)]
    run_batch(_configs(1, ("dmdgps",)), dirs, progress=False)
    again = run_batch(_configs(2, ("dmdgps",)), dirs, progress=False)
    assert [_numbers(r) for r in again] == [_numbers(r) for r in full]
    solo = tmp_path / "solo"
    run_batch(_configs(1, ("dmdgps",), (1,)), [solo], progress=False)
    rows = run(small_config("algo=dmdgps", "seed=1", "iterations=2", *QUIET), solo)
    assert _numbers(rows) == _numbers(full[1])


def test_stacked_adam_is_the_packed_loop_to_float32_rounding():
    """Two networks on data of different sizes: the stacked loop's parameters, moments and losses
    are each network's packed loop's to float32 rounding (batched products sum in another order)."""
    g = torch.Generator().manual_seed(3)
    shapes = [(8, 5), (8, 8), (2, 8)]
    n = sum(o * (i + 1) for o, i in shapes)
    runs = []
    for S in (40, 57):
        P = torch.randn(S, 2, 2, generator=g)
        runs.append(dict(theta=0.3 * torch.randn(n, generator=g), xs=torch.randn(S, 5, generator=g),
                         mus=torch.randn(S, 2, generator=g), P=P @ P.mT + torch.eye(2),
                         idx=torch.randint(S, (60, 16), generator=g)))
    hyper = dict(lr=1e-2, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0)
    theta = torch.stack([r["theta"] for r in runs])
    m1, m2, step = torch.zeros_like(theta), torch.zeros_like(theta), torch.tensor([0.0, 0.0])
    losses = stacked_adam_loop(theta, m1, m2, step, shapes, [r["xs"] for r in runs], [r["mus"] for r in runs],
                               [r["P"] for r in runs], [r["idx"] for r in runs], 60, 7, hyper)
    for j, r in enumerate(runs):
        t, a, b = r["theta"].clone(), torch.zeros(n), torch.zeros(n)
        ref = packed_adam_loop(t, a, b, torch.tensor(0.0), shapes, r["xs"], r["mus"], r["P"], r["idx"], 60, 7, hyper)
        assert torch.allclose(losses[j], ref, rtol=1e-4, atol=1e-6)
        assert torch.allclose(theta[j], t, rtol=1e-4, atol=1e-5)
        assert torch.allclose(m2[j], b, rtol=1e-3, atol=1e-9)
        assert not torch.equal(theta[j], r["theta"])  # it trained


def test_supervised_steps_is_supervised_step_per_network():
    """The stacked step 9 leaves each network and Adam state as supervised_step does (to float32
    rounding), drawing each network's minibatches from its own generator; full batches fall back
    to supervised_step itself (bitwise)."""
    g = torch.Generator().manual_seed(5)
    data = []
    for S in (30, 45):
        P = torch.randn(S, 3, 3, generator=g, dtype=torch.float64)
        data.append((torch.randn(S, 6, generator=g, dtype=torch.float64), torch.randn(S, 3, generator=g,
                    dtype=torch.float64), P @ P.mT + torch.eye(3, dtype=torch.float64)))

    def fresh(seed):
        torch.manual_seed(seed)
        p = GlobalPolicy(6, 3, hidden=(10, 10))
        return p, make_optimizer(p, lr=1e-2)

    for batch_size, exact in ((8, False), (None, True)):
        nets = [fresh(s) for s in (0, 1)]
        refs = [fresh(s) for s in (0, 1)]
        out = supervised_steps([p for p, _ in nets], *[list(c) for c in zip(*data)], 40, batch_size,
                               [torch.Generator().manual_seed(s) for s in (0, 1)], [o for _, o in nets])
        for (p, _), (q, o), (x, mu, P), s, ls in zip(nets, refs, data, (0, 1), out):
            ref = supervised_step(q, x, mu, P, iterations=40, batch_size=batch_size,
                                  generator=torch.Generator().manual_seed(s), optimizer=o)
            close = torch.equal if exact else (lambda a, b: torch.allclose(a, b, rtol=1e-4, atol=1e-6))
            assert close(ls, ref)
            assert all(close(a, b) for a, b in zip(p.state_dict().values(), q.state_dict().values()))


def test_stacked_batch_first_iteration_matches_each(tmp_path):
    """With step 9 stacked, the first iteration's metrics are those of step 9 each in turn to
    float32 rounding (later iterations drift apart as Adam amplifies rounding: RESULTS.md
    compares the learning curves over seeds instead)."""
    cfgs = _configs(1, ("dmdgps",))
    each = run_batch(cfgs, [tmp_path / f"e{i}" for i in range(2)], progress=False)
    stacked = run_batch(cfgs, [tmp_path / f"s{i}" for i in range(2)], supervised=supervised_stacked, progress=False)
    for a, b in zip(each, stacked):
        ra, rb = a[0], b[0]
        assert ra["supervised_loss"] == pytest.approx(rb["supervised_loss"], rel=1e-3)
        assert ra["final_dist_train"] == pytest.approx(rb["final_dist_train"], rel=1e-3)
        assert ra["mean_sample_cost"] == rb["mean_sample_cost"]  # step 3 comes before any step 9


def test_what_cannot_share_a_batch_is_refused_by_name():
    with pytest.raises(ConfigError, match=r"horizon = 20 in run 1, 30 in run 0"):
        check_batchable([small_config(), small_config("horizon=20")])
    with pytest.raises(ConfigError, match=r"algo.sample_from = 'global'.*allowed: local"):
        check_batchable([small_config("algo.sample_from=global")])
    with pytest.raises(ConfigError, match=r"algo.train_policy = False in run 1"):
        check_batchable([small_config("algo=mdgps"), small_config("algo=trajopt")])
    check_batchable([small_config("algo=mdgps", "seed=3"), small_config("algo=dmdgps", "bounds=mild")])


def test_command_line_user_errors_exit_2_with_one_line(tmp_path):
    for args, says in ((["--seeds", "3-1"], "--seeds"), (["--", "iteratons=3"], "did you mean 'iterations'"),
                       (["--variant", "horizon=20", "--variant", "horizon=30", "--out", str(tmp_path)], "horizon")):
        p = subprocess.run([sys.executable, "-m", "dgps.batch", *args], capture_output=True, text=True)
        assert p.returncode == 2, p.stderr
        assert says in p.stderr.strip().splitlines()[-1]


def test_command_line_writes_run_directories_that_eval_and_resume_read(tmp_path):
    """`python -m dgps.batch` writes one run directory per (variant, seed); `dgps.eval` reads one,
    and the same command with more iterations resumes every run."""
    small = ["horizon=30", "samples=3", "task.policy.iterations=30", "record=false", "figures=false",
             "progress=false"]
    cmd = [sys.executable, "-m", "dgps.batch", "--seeds", "0-1", "--variant", "algo=mdgps", "--variant",
           "algo=dmdgps", "--out", str(tmp_path)]
    p = subprocess.run([*cmd, "--", "iterations=1", *small], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    dirs = sorted(d.name for d in tmp_path.iterdir())
    assert dirs == ["algo-dmdgps_s0", "algo-dmdgps_s1", "algo-mdgps_s0", "algo-mdgps_s1"]
    run_dir = tmp_path / "algo-dmdgps_s1"
    assert (run_dir / "config_resolved.yaml").is_file() and (run_dir / "checkpoints" / "policy_iter000.pt").is_file()
    e = subprocess.run([sys.executable, "-m", "dgps.eval", str(run_dir), f"out={tmp_path / 'eval'}"],
                       capture_output=True, text=True)
    assert e.returncode == 0, e.stderr
    assert (tmp_path / "eval" / "eval.json").is_file()
    p = subprocess.run([*cmd, "--", "iterations=2", *small], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert p.stdout.count("resumed from") == 4
    with open(run_dir / "metrics.csv") as fh:
        assert [r.split(",")[0] for r in fh.read().splitlines()[1:]] == ["0", "1"]
