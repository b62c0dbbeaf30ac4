"""Entry point: `python -m dgps.train task=planar3 algo=dmdgps dynamics=fitted seed=0` (or `dgps-train`).

Hydra composes conf/config.yaml; dgps.config validates it; dgps.run.runner.run trains and writes the run
directory (resolved config, metrics.csv, checkpoints/, rollouts.rrd, figures/).

Resume: `python -m dgps.train resume=<run dir>` (or running again with the same hydra.run.dir)
continues from <run dir>/checkpoints/last.pt with the run's own config; only the run-control fields
(iterations, device, record, figures, progress, ...; `dgps.config.RUN_CONTROL_FIELDS`) may be changed
on the command line. A checkpoint written by a version with another checkpoint format
(`dgps.run.checkpoint.CHECKPOINT_FORMAT`) is refused: start a new run. The continuation's
recording goes to rollouts.resume<k>.rrd. `resume=` runs Hydra in <run dir> itself
(`_resume_in_place`): the session's log is appended to <run dir>/train.log and no other run
directory is created.

Run directory: one live run at a time. The run holds an exclusive lock on <run dir>/.lock
(`dgps.run.run_io.lock_run_dir`) from before it writes anything there until it exits; a second run
started into the same directory (or resuming it) refuses at start-up. A start that fails before
the run begins (config error, directory in use) removes the directory Hydra created for it when
it holds nothing but the files Hydra wrote for this launch.

Command line: a key the schema does not have, or a config-group option conf/ does not hold, is
refused before Hydra composes anything or creates a run directory, naming the nearest valid ones
(`iteratons=5`: "config error: iteratons: no such field; did you mean 'iterations'?"; `cli`).

Exit status: 0 done; 2 a user error (bad config, a mistyped key or option, robot file or
checkpoint, run directory in use: one line on stderr, no traceback); 3 the run refused to write a
non-finite state (the last checkpoint is intact); 128 + signal number when SIGINT/SIGTERM stopped
it after a consistent checkpoint; 130 when Ctrl-C stopped it at start-up or, pressed a second
time, mid-iteration. Either way one line on stderr says where it stopped and how to resume, no
traceback (`dgps.run.interrupt`).
"""
from __future__ import annotations

# The imports of dgps, torch and Hydra's internals stay inside the functions: `--help`, shell
# completion and a mistyped key answer without loading torch, and a parallel job's Warp cache
# path (`_isolate_warp_cache`) is set before anything imports warp.
import contextlib
import io
import logging
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from omegaconf import DictConfig

CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")
log = logging.getLogger("dgps.train")


def _isolate_warp_cache() -> None:
    """Parallel launchers run jobs in separate processes: give each its own Warp kernel cache.

    Warp reads the path once, at initialization, so a reused worker process keeps the cache of its
    first job: one cache per worker process, never shared by two processes at once. The job's
    cache starts with the main cache's compiled modules (`dgps.run.warp_cache.seed_cache`), so a job
    compiles only what the main cache lacks.
    """
    from hydra.core.hydra_config import HydraConfig

    from dgps.run.warp_cache import seed_cache, warp_cache_in_use

    hc = HydraConfig.get()
    target = str(hc.launcher.get("_target_", ""))
    if ("joblib" in target or "submitit" in target) and warp_cache_in_use() is None:
        base = os.environ.get("WARP_CACHE_PATH", str(Path.home() / ".cache" / "warp"))
        job = Path(base) / f"job{hc.job.num}"
        seed_cache(base, job)
        os.environ["WARP_CACHE_PATH"] = str(job)


def _explicit_keys() -> list[str]:
    """Keys set on the command line (Hydra's task overrides), e.g. ['samples', 'algo']."""
    from hydra.core.hydra_config import HydraConfig

    return [o.split("=", 1)[0].strip() for o in HydraConfig.get().overrides.task]


def _fresh_hydra_files() -> list[Path] | None:
    """The files Hydra wrote into its output directory for this launch, when that is all it holds:
    `.hydra/{config,hydra,overrides}.yaml` and the job's log file, still empty (nothing logged yet,
    so it is not the log of an earlier session in a reused directory). None when the directory
    holds anything else (a run, a previous session's log, a launcher's record): never removed.

    Called first thing in `main`, before we write anything, so "this launch" is what Hydra did."""
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    out = Path(hc.runtime.output_dir).resolve()
    if not out.is_dir():
        return None
    files = []
    if hc.output_subdir:
        files += [out / hc.output_subdir / n for n in ("config.yaml", "hydra.yaml", "overrides.yaml")]
    for h in logging.getLogger().handlers:
        if not isinstance(h, logging.FileHandler):
            continue
        path = Path(h.baseFilename).resolve()
        if path.parent == out:
            if path.exists() and path.stat().st_size > 0:
                return None
            files.append(path)
    allowed = {f.name for f in files} | ({hc.output_subdir} if hc.output_subdir else set())
    if any(p.name not in allowed for p in out.iterdir()):
        return None
    return files


def _refuse(message: str, fresh_files: list[Path] | None, status: int = 2) -> None:
    """Exit `status` with one line on stderr; remove Hydra's output directory if this launch put only
    Hydra's own files there (`_fresh_hydra_files`), so a failed start leaves no empty run directory."""
    from hydra.core.hydra_config import HydraConfig

    if fresh_files is not None:
        for h in list(logging.getLogger().handlers):  # close the job log before deleting it
            if isinstance(h, logging.FileHandler) and Path(h.baseFilename).resolve() in fresh_files:
                logging.getLogger().removeHandler(h)
                h.close()
        from dgps.run.run_io import remove_dir_holding_only

        remove_dir_holding_only(Path(HydraConfig.get().runtime.output_dir).resolve(), fresh_files)
    print(message, file=sys.stderr)
    sys.exit(status)


def prepare(cfg: DictConfig):
    """Composed config -> (typed config, run directory); raises ConfigError for user errors."""
    from hydra.core.hydra_config import HydraConfig

    from dgps.config import ConfigError, resume_config, to_typed
    from dgps.run.checkpoint import load_for_resume

    typed = to_typed(cfg)
    if typed.resume:
        run_dir = Path(typed.resume).expanduser()
        if not (run_dir / "checkpoints" / "last.pt").is_file():
            raise ConfigError(f"config error: resume = {typed.resume!r}: no checkpoint at "
                              f"{run_dir / 'checkpoints' / 'last.pt'} (give the directory of a started run)")
    else:
        run_dir = Path(HydraConfig.get().runtime.output_dir)
    last = run_dir / "checkpoints" / "last.pt"
    if last.is_file():
        ck = load_for_resume(last)  # refuses a checkpoint of another format (dgps.run.checkpoint)
        typed = resume_config(typed, ck["config"], _explicit_keys())
    return typed, run_dir


def _overrides_to_check(argv: list[str]) -> list[str] | None:
    """The overrides of a command line that composes conf/ (a run, --multirun, and --cfg, --help,
    --hydra-help, --info, which compose it to show it); None when there is nothing for
    `check_overrides` to check, and Hydra answers as it always has: shell completion (partial words),
    --experimental-rerun (a pickled config), --version or a flag Hydra refuses, or another config
    search path (--config-path, --config-dir, hydra.searchpath), whose groups conf/ does not list."""
    # the parser hydra.main itself uses, so flags and overrides split exactly as Hydra splits them
    from hydra._internal.utils import get_args_parser

    try:
        # quiet: on --version or a bad flag Hydra parses again and prints its own answer
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            args = get_args_parser().parse_args(argv)
    except SystemExit:
        return None
    if args.shell_completion or args.experimental_rerun:
        return None
    moves_search_path = any(o.lstrip("+~").startswith("hydra.searchpath") for o in args.overrides)
    if args.config_path or args.config_dir or moves_search_path:
        return None
    return args.overrides


def _resume_in_place(argv: list[str]) -> list[str]:
    """`resume=<run dir>` -> the same command line with `hydra.run.dir=<run dir>` and
    `hydra.output_subdir=null` added, so that the resumed session logs into <run dir>/train.log and
    Hydra creates no directory of its own (it would be named after the default task and algorithm,
    not the resumed run's) and keeps the run's `.hydra/` record of how it was first launched.

    Unchanged when there is nothing to redirect: no resume (or null), a sweep, hydra.run.dir given
    on the command line (the user's choice), or no checkpoint in the directory, where `prepare`
    refuses as before and the start removes the directory Hydra made for it. A path Hydra's
    override grammar cannot quote (both quote characters, or `${`, which it would interpolate)
    keeps Hydra's directory too."""
    from hydra._internal.utils import get_args_parser
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            args = get_args_parser().parse_args(argv)
        overrides = OverridesParser.create().parse_overrides(args.overrides)
    except Exception:  # noqa: BLE001 - Hydra reports a command line it cannot parse itself
        return argv
    if args.multirun or any(o.key_or_group.startswith("hydra.run.dir") for o in overrides):
        return argv
    resume = [o.value() for o in overrides if o.key_or_group == "resume" and not o.is_delete()]
    if not resume or not isinstance(resume[-1], str) or not resume[-1]:
        return argv
    run_dir = os.path.abspath(os.path.expanduser(resume[-1]))
    if not os.path.isfile(os.path.join(run_dir, "checkpoints", "last.pt")) or "${" in run_dir:
        return argv
    quote = "'" if "'" not in run_dir else '"'
    if quote in run_dir:
        return argv
    return [*argv, f"hydra.run.dir={quote}{run_dir}{quote}", "hydra.output_subdir=null"]


def cli() -> None:
    """`python -m dgps.train` and `dgps-train`: refuse a mistyped key or config-group option with
    one line naming the nearest valid ones (exit 2), then run Hydra's `main` as before.

    Here, not in `main`: Hydra applies the overrides before `main`'s body runs, and reports a
    failure itself (several lines, exit 1), so the check has to come first. Ctrl-C from here on is
    `dgps.run.interrupt`'s: one line, exit 130."""
    from dgps.run import interrupt

    interrupt.install()
    from dgps.run.console import quiet_warp

    quiet_warp()  # no Warp greeting or module-load lines between the progress bar's updates
    from dgps.config import ConfigError
    from dgps.run.cli_keys import check_overrides

    overrides = _overrides_to_check(sys.argv[1:])
    if overrides is not None:
        try:
            check_overrides(overrides)
        except ConfigError as e:
            print(str(e), file=sys.stderr)
            sys.exit(2)
    sys.argv[1:] = _resume_in_place(sys.argv[1:])
    main()


def main():
    """Hydra's entry point: compose conf/ with the command line's overrides and run `_job`.

    hydra is imported here, not at the module's top, so that it loads under `cli`'s Ctrl-C handler."""
    import hydra

    return hydra.main(config_path=CONF_DIR, config_name="config", version_base=None)(_job)()


INTERRUPTED_AT_START = "interrupted during start-up; nothing was run"


def _job(cfg: DictConfig) -> float:
    from dgps.run import interrupt
    from dgps.config import ConfigError

    fresh_files = _fresh_hydra_files()
    if interrupt.pressed():  # during the imports or Hydra's composition
        _refuse(INTERRUPTED_AT_START, fresh_files, interrupt.EXIT_INTERRUPTED)
    try:
        typed, run_dir = prepare(cfg)
    except ConfigError as e:
        _refuse(str(e), fresh_files)
    if interrupt.pressed():
        _refuse(INTERRUPTED_AT_START, fresh_files, interrupt.EXIT_INTERRUPTED)
    interrupt.raise_from_now_on()
    try:
        from dgps.run.run_io import RunDirInUse, lock_run_dir

        _isolate_warp_cache()
        run_dir.mkdir(parents=True, exist_ok=True)
        try:
            lock = lock_run_dir(run_dir)  # before the first write: never touch a live run's files
        except RunDirInUse as e:
            _refuse(str(e), fresh_files)
        with lock:
            rows = _train(typed, run_dir)
    except KeyboardInterrupt:  # during the model build, or a second Ctrl-C in the loop: stop now
        _stop(run_dir, interrupt.EXIT_INTERRUPTED)
    except Exception:
        if not interrupt.pressed():
            raise
        _stop(run_dir, interrupt.EXIT_INTERRUPTED)  # an error the interruption caused (a broken import)
    if getattr(rows, "stopped_by", None):  # the first Ctrl-C (or SIGTERM) in the loop: stopped after a checkpoint
        _stop(run_dir, 128 + int(rows.stopped_by))
    log.info("run directory: %s", run_dir)
    print(f"run directory: {run_dir}")
    last = rows[-1].get("final_dist_train") if rows else None
    return float("nan") if last is None else float(last)


def _stop(run_dir: Path, status: int) -> None:
    """One line naming where the run stopped and how to go on (`dgps.run.interrupt.message`), exit `status`."""
    from dgps.run import interrupt

    interrupt.leave_on_next()
    text = interrupt.message(run_dir)
    log.info("%s", text)
    print(text, file=sys.stderr)
    sys.exit(status)


def _train(typed, run_dir: Path):
    """Write the resolved config and run the loop; user and numerical errors exit 2 and 3."""
    from dgps.config import ConfigError
    from dgps.run.finite import NonFiniteError
    from dgps.run.runner import run
    from dgps.run.run_io import write_resolved_config

    write_resolved_config(run_dir, typed)
    try:
        return run(typed, run_dir)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        sys.exit(2)
    except NonFiniteError as e:
        print(f"numerical error: {e}", file=sys.stderr)
        sys.exit(3)


if __name__ == "__main__":
    cli()
