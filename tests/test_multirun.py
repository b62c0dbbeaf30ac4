"""Hydra sweeps: the basic launcher (default suite) and the parallel joblib launcher (slow)."""
import os
import subprocess
import sys

import pytest

from dgps.tools.sweep_report import summarize

TINY = ["iterations=1", "horizon=15", "samples=3", "task.policy.iterations=10", "progress=false", "record=false"]


def _sweep(tmp_path, extra):
    env = dict(os.environ)
    p = subprocess.run([sys.executable, "-m", "dgps.train", "--multirun", "algo=mdgps,dmdgps", "seed=0,1",
                        *TINY, *extra, f"hydra.sweep.dir={tmp_path}"],
                       capture_output=True, text=True, env=env, timeout=900)
    assert p.returncode == 0, p.stderr[-2000:]
    runs = sorted(d.name for d in tmp_path.iterdir() if d.is_dir())
    assert runs == ["0_planar3_mdgps_fitted_s0", "1_planar3_mdgps_fitted_s1", "2_planar3_dmdgps_fitted_s0",
                    "3_planar3_dmdgps_fitted_s1"]
    for r in runs:
        assert (tmp_path / r / "metrics.csv").exists() and (tmp_path / r / "config_resolved.yaml").exists()
    s = summarize(tmp_path, figures=False)
    assert s["n_runs"] == 4
    return s, p.stdout


def test_basic_launcher_sweep(tmp_path):
    _sweep(tmp_path, [])


@pytest.mark.slow
def test_joblib_launcher_sweep_with_own_warp_caches_seeded_from_the_main_one(tmp_path, monkeypatch):
    cache = tmp_path.parent / f"{tmp_path.name}_warp"
    monkeypatch.setenv("WARP_CACHE_PATH", str(cache))
    _sweep(tmp_path / "warm", [])  # one process at a time: the main cache gets every module the sweep needs
    _, out = _sweep(tmp_path / "sweep", ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"])
    # one cache per worker process (named after its first job; loky reuses workers), never shared
    names = sorted(p.name for p in cache.iterdir() if p.name.startswith("job"))
    assert 1 <= len(names) <= 2 and set(names) <= {"job0", "job1", "job2", "job3"}
    # each started with the main cache's modules, so no job compiled any
    (version,) = [p.name for p in cache.iterdir() if p.name[:1].isdigit()]
    main_modules = {p.name for p in (cache / version).iterdir()}
    assert main_modules and all(main_modules <= {p.name for p in (cache / n / version).iterdir()} for n in names)
    assert "(compiled)" not in out and "(cached)" in out, out[-3000:]
