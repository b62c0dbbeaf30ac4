"""Every command-line entry point answers --help with its usage and exit status 0 (no run, no
training): the tools and benchmarks are found by their `if __name__ == "__main__":`, so a new one
is checked without being listed here."""
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAIN_GUARD = re.compile(r"^if __name__ == .__main__.:", re.M)


def _modules_with_main(folder: str) -> list[str]:
    """`python -m` names of the modules in ROOT/folder (not below) that run as a script."""
    out = []
    for p in sorted((ROOT / folder).glob("*.py")):
        if MAIN_GUARD.search(p.read_text()):
            name = ".".join(p.relative_to(ROOT).with_suffix("").parts)
            out.append(name.removesuffix(".__main__"))
    return out


# argparse (or, for dgps.eval, its own key=value parser): the output starts with "usage"
USAGE_ENTRY_POINTS = ["dgps.eval", "physics.demo", *_modules_with_main("dgps/tools"), *_modules_with_main("bench")]


def _help(module: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", module, "--help"], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)


def test_the_entry_points_are_found():
    for m in ("dgps.tools.sweep_report", "dgps.tools.diagnostics", "dgps.tools.dualist_scales",
              "dgps.tools.compare_linearization", "bench", "bench.learning", "bench.iteration", "bench.lqg"):
        assert m in USAGE_ENTRY_POINTS


@pytest.mark.parametrize("module", USAGE_ENTRY_POINTS)
def test_help_prints_usage(module):
    p = _help(module)
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("usage"), p.stdout[:500] + p.stderr[-2000:]
    assert f"python -m {module} " in p.stdout.splitlines()[0], p.stdout.splitlines()[0]


def test_train_help_is_hydras():
    """dgps.train is a Hydra app: --help lists the config groups and the config."""
    p = _help("dgps.train")
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith("train is powered by Hydra"), p.stdout[:500]
    assert "== Config ==" in p.stdout and "algo: " in p.stdout
