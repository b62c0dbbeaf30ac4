"""Many runs of one task in one process: `python -m dgps.batch` (or `dgps-batch`).

    python -m dgps.batch --seeds 0-9 --variant algo=mdgps --variant "algo=dmdgps bounds=mild" \
        --out runs/batch/planar3 -- iterations=50

trains every (variant, seed) in lockstep (`dgps.run.batch.run_batch`): one sampling for all runs,
one dual solve per variant, every network's supervised step together (--supervised stacked, the
default on CUDA) or each in turn (each, the default on the CPU: bitwise the numbers of the run
alone). The overrides after `--` apply to every run; a --variant adds its own (space-separated;
none given: the config's defaults). Runs may differ only in their seed and their `algo`
(`dgps.algo.lockstep.check_batchable`).

Each run writes <out>/<variant>_s<seed>/ as `python -m dgps.train` writes its run directory
(config_resolved.yaml, metrics.csv, checkpoints/, figures/, rollouts.rrd): `dgps.eval` and
`dgps.tools.sweep_report <out>` read it, and `python -m dgps.train resume=<run dir>` resumes it
alone. The same command again resumes every run from its last checkpoint. A run directory in use
by another process is refused at start-up. Exit status: 0 done; 2 a user error (one line on stderr);
3 a run refused to write a non-finite state; 128 + signal number when SIGINT/SIGTERM stopped it
after a consistent checkpoint.
"""
from __future__ import annotations

import argparse
import contextlib
import re
import sys
from pathlib import Path

USAGE_EXAMPLE = 'python -m dgps.batch --seeds 0-4 --variant algo=mdgps --variant algo=dmdgps -- iterations=25'


def parse_seeds(text: str) -> list[int]:
    """'0-4,7' -> [0, 1, 2, 3, 4, 7] (each seed once, in order; ValueError naming what is wrong)."""
    seeds: list[int] = []
    for part in text.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not m:
            raise ValueError(f"{part!r} is not a seed or a range a-b of seeds >= 0")
        lo, hi = int(m[1]), int(m[2] if m[2] is not None else m[1])
        if hi < lo:
            raise ValueError(f"{part!r}: the range ends before it starts")
        seeds += [s for s in range(lo, hi + 1) if s not in seeds]
    return seeds


def variant_label(overrides: list[str]) -> str:
    """A folder name for a variant's overrides: 'algo=dmdgps bounds=mild' -> 'algo-dmdgps_bounds-mild'."""
    text = "_".join(o.replace("=", "-") for o in overrides) or "default"
    return re.sub(r"[^A-Za-z0-9._+-]", "-", text)


def _args(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m dgps.batch", description=__doc__.split("\n\n")[0],
                                 epilog=f"example: {USAGE_EXAMPLE}")
    ap.add_argument("--seeds", default="0", help="comma list or ranges of seeds (default 0)")
    ap.add_argument("--variant", action="append", default=[],
                    help="a variant's overrides, space-separated (repeatable; default: the config's own)")
    ap.add_argument("--out", default="runs/batch", help="directory of the run directories (default runs/batch)")
    ap.add_argument("--supervised", choices=("auto", "each", "stacked"), default="auto",
                    help="step 9 of the runs: each in turn (bitwise a run alone) or stacked in one loop "
                         "(float32 rounding); auto: stacked on CUDA, each on the CPU")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides for every run (after --)")
    args = ap.parse_args(argv)
    try:
        args.seed_list = parse_seeds(args.seeds)
    except ValueError as e:
        ap.error(f"--seeds: {e}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = _args(sys.argv[1:] if argv is None else argv)
    from dgps.config import ConfigError, compose
    from dgps.run.cli_keys import check_overrides
    from dgps.run.console import quiet_warp

    quiet_warp()
    variants = [v.split() for v in args.variant] or [[]]
    plan = []
    try:
        for v in variants:
            check_overrides([*args.overrides, *v])
            for s in args.seed_list:
                cfg = compose([*args.overrides, *v, f"seed={s}"])
                d = Path(args.out) / f"{variant_label(v)}_s{s}"
                plan.append((_resumed(cfg, d, [*args.overrides, *v]), d))
        from dgps.algo.lockstep import check_batchable

        check_batchable([c for c, _ in plan])  # before any run directory is made
        return _train(plan, args.supervised)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return 2


def _resumed(cfg, run_dir: Path, overrides: list[str]):
    """A run directory with a checkpoint continues with the config it was started with (only the
    run-control fields may change: `dgps.config.resume_config`, as `python -m dgps.train`)."""
    from dgps.config import resume_config
    from dgps.run.checkpoint import load_for_resume

    last = run_dir / "checkpoints" / "last.pt"
    if not last.is_file():
        return cfg
    return resume_config(cfg, load_for_resume(last)["config"], [o.split("=", 1)[0] for o in overrides])


def _train(plan, supervised: str) -> int:
    from dgps.algo.lockstep import SUPERVISED
    from dgps.config import ConfigError
    from dgps.run.batch import run_batch
    from dgps.run.finite import NonFiniteError
    from dgps.run.run_io import RunDirInUse, lock_run_dir

    if supervised == "auto":
        supervised = "stacked" if plan[0][0].device.startswith("cuda") else "each"
    with contextlib.ExitStack() as locks:
        try:
            for _, d in plan:
                d.mkdir(parents=True, exist_ok=True)
                locks.enter_context(lock_run_dir(d))  # before the first write: never touch a live run's files
        except RunDirInUse as e:
            raise ConfigError(str(e)) from None
        try:
            rows = run_batch([c for c, _ in plan], [d for _, d in plan], supervised=SUPERVISED[supervised],
                             progress=plan[0][0].progress)
        except NonFiniteError as e:
            print(f"numerical error: {e}", file=sys.stderr)
            return 3
    stopped = [r.stopped_by for r in rows if r.stopped_by]
    print(f"{len(plan)} run directories under {plan[0][1].parent}")
    if stopped:
        print(f"stopped by signal {stopped[0]}; run the same command again to resume", file=sys.stderr)
        return 128 + int(stopped[0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
