"""A job's own Warp kernel cache seeded from the main cache (dgps.run.warp_cache): the main cache's
compiled modules linked (or copied) in, nothing of the job's own overwritten."""
import os
from pathlib import Path

import pytest

from dgps.run import warp_cache
from dgps.run.warp_cache import seed_cache


def _module(root: Path, name: str, text: str, version: str = "1.19.0") -> Path:
    d = root / version / name
    d.mkdir(parents=True)
    for ext in ("cpp", "cpu0a1b2c3d.o", "meta"):
        (d / f"{name}.{ext}").write_text(f"{text} {ext}")
    return d


@pytest.fixture
def main_cache(tmp_path):
    main = tmp_path / "warp"
    _module(main, "wp_rollout_n3_aaaaaaa", "main rollout")
    _module(main, "wp_lqg_sweep_bbbbbbb", "main sweep")
    _module(main, "wp_lqg_cost_ccccccc_p4242_t7", "half-built")  # Warp is building it right now
    _module(main, "wp_old_ddddddd", "older warp", version="1.18.0")
    (main / "1.19.0" / "stray.txt").write_text("not a module")
    _module(main / "job0", "wp_other_eeeeeee", "job0's own")  # another job's cache inside the main one
    return main


def _tree(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_text() for p in sorted(root.rglob("*")) if p.is_file()}


def test_an_empty_job_cache_gets_every_finished_module_of_the_main_one(main_cache):
    job = main_cache / "job1"
    added = seed_cache(main_cache, job)
    assert sorted(p.relative_to(job).as_posix() for p in added) == [
        "1.18.0/wp_old_ddddddd", "1.19.0/wp_lqg_sweep_bbbbbbb", "1.19.0/wp_rollout_n3_aaaaaaa"]
    got = _tree(job)
    assert got == {k: v for k, v in _tree(main_cache).items()
                   if k.startswith(("1.19.0/wp_rollout", "1.19.0/wp_lqg_sweep", "1.18.0/"))}
    # hard links on one file system: no copy, no space
    f = "1.19.0/wp_rollout_n3_aaaaaaa/wp_rollout_n3_aaaaaaa.meta"
    assert os.stat(job / f).st_ino == os.stat(main_cache / f).st_ino
    assert not any(p.name.startswith(".") for p in (job / "1.19.0").iterdir())  # no temporary left


def test_a_module_the_job_has_is_not_overwritten(main_cache):
    job = main_cache / "job1"
    own = _module(job, "wp_lqg_sweep_bbbbbbb", "job1's own")
    (own / "extra.o").write_text("built by job1")
    before = _tree(own)
    added = seed_cache(main_cache, job)
    assert [p.name for p in added] == ["wp_old_ddddddd", "wp_rollout_n3_aaaaaaa"]
    assert _tree(own) == before
    assert seed_cache(main_cache, job) == []  # seeding again adds nothing


def test_copies_where_links_are_refused(main_cache, monkeypatch):
    def no_links(src, dst):
        raise PermissionError("links not allowed here")

    monkeypatch.setattr(warp_cache.os, "link", no_links)
    job = main_cache.parent / "elsewhere" / "job3"
    seed_cache(main_cache, job)
    f = "1.19.0/wp_rollout_n3_aaaaaaa/wp_rollout_n3_aaaaaaa.cpu0a1b2c3d.o"
    assert (job / f).read_text() == "main rollout cpu0a1b2c3d.o"
    assert os.stat(job / f).st_ino != os.stat(main_cache / f).st_ino


def test_nothing_to_seed_from(tmp_path):
    assert seed_cache(tmp_path / "missing", tmp_path / "job0") == []
    assert not (tmp_path / "job0").exists()
    main = tmp_path / "warp"
    _module(main, "wp_a_1234567", "a")
    assert seed_cache(main, main) == []  # a cache is not its own job's
