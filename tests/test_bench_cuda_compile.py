"""bench.cuda_compile's table of the Warp modules that `pytest -m cuda` needs follows the suite."""
from bench import cuda_compile as cc


def test_table_lists_every_cuda_test_with_its_slow_mark():
    got = cc.collected()
    assert got is not None, "pytest --co -m cuda collected nothing"
    assert cc.table_problems(got) == []


def test_each_entry_builds_its_own_module():
    mods = [e.build() for e in cc.ENTRIES]
    names = [m.name for m in mods]
    assert len(set(names)) == len(names), names
    assert all(m.kernels for m in mods), names
