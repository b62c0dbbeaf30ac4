"""`python -m bench [--device cpu]`: every benchmark of the suite, one table each."""
from __future__ import annotations

import argparse
import importlib
import sys

SUITE = ["bench.physics", "bench.lqg", "bench.cost", "bench.iteration"]
# the suite's side-by-side baseline of each benchmark where it is not built in (physics: autodiff
# against finite differences, lqg: the sequential original scheme); on the CPU the iteration runs
# against the sequential loop (the pipeline is CPU-only)
CPU_BASELINE = {"bench.iteration": ["--baseline-overrides", "pipeline=false", "--rounds", "2"]}


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--only", default=None, help="comma-separated subset of: " + ", ".join(SUITE))
    args, rest = ap.parse_known_args()
    names = SUITE if args.only is None else [f"bench.{n.split('.')[-1]}" for n in args.only.split(",")]
    failed = []
    for name in names:
        print(f"\n===== {name} =====", flush=True)
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as e:
            print(f"(skipped: {e})")
            continue
        extra = CPU_BASELINE.get(name, []) if args.device == "cpu" and not rest else []
        rc = mod.main(["--device", args.device, *extra, *rest])
        if rc:
            failed.append(name)
    if failed:
        print("failed:", ", ".join(failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
