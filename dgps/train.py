"""Entry point: `python -m dgps.train task=planar3 algo=dmdgps dynamics=fitted seed=0` (or `dgps-train`).

Hydra composes conf/config.yaml; dgps.config validates it; dgps.mdgps.run trains and writes the run
directory (resolved config, metrics.csv, checkpoints/, rollouts.rrd, figures/).

Resume: `python -m dgps.train resume=<run dir>` (or running again with the same hydra.run.dir)
continues from <run dir>/checkpoints/last.pt with the run's own config; only the run-control fields
(iterations, device, record, figures, progress, ...; `dgps.config.RUN_CONTROL_FIELDS`) may be changed
on the command line. The continuation's recording goes to rollouts.resume<k>.rrd.

Exit status: 0 done; 2 a user error (bad config, robot file or checkpoint: one line on stderr, no
traceback); 3 the run refused to write a non-finite state (the last checkpoint is intact);
128 + signal number when SIGINT/SIGTERM stopped it after a consistent checkpoint.
"""
from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig

CONF_DIR = str(Path(__file__).resolve().parent.parent / "conf")
log = logging.getLogger("dgps.train")


def _isolate_warp_cache() -> None:
    """Parallel launchers run jobs in separate processes: give each its own Warp kernel cache.

    Warp reads the path once, at initialization, so a reused worker process keeps the cache of its
    first job: one cache per worker process, never shared by two processes at once.
    """
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    target = str(hc.launcher.get("_target_", ""))
    if "joblib" in target or "submitit" in target:
        base = os.environ.get("WARP_CACHE_PATH", str(Path.home() / ".cache" / "warp"))
        os.environ["WARP_CACHE_PATH"] = str(Path(base) / f"job{hc.job.num}")


def _explicit_keys() -> list[str]:
    """Keys set on the command line (Hydra's task overrides), e.g. ['samples', 'algo']."""
    from hydra.core.hydra_config import HydraConfig

    return [o.split("=", 1)[0].strip() for o in HydraConfig.get().overrides.task]


def prepare(cfg: DictConfig):
    """Composed config -> (typed config, run directory); raises ConfigError for user errors."""
    from hydra.core.hydra_config import HydraConfig

    from dgps.config import ConfigError, resume_config, to_typed
    from dgps.mdgps import _load_for_resume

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
        ck = _load_for_resume(last)
        if "config" in ck:
            typed = resume_config(typed, ck["config"], _explicit_keys())
    return typed, run_dir


@hydra.main(config_path=CONF_DIR, config_name="config", version_base=None)
def main(cfg: DictConfig) -> float:
    from omegaconf import OmegaConf

    from dgps.config import ConfigError
    from dgps.guards import NonFiniteError

    try:
        typed, run_dir = prepare(cfg)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        sys.exit(2)
    _isolate_warp_cache()
    from dgps.mdgps import run

    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config_resolved.yaml").write_text(OmegaConf.to_yaml(OmegaConf.structured(typed)))
    try:
        rows = run(typed, run_dir)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        sys.exit(2)
    except NonFiniteError as e:
        print(f"numerical error: {e}", file=sys.stderr)
        sys.exit(3)
    log.info("run directory: %s", run_dir)
    print(f"run directory: {run_dir}")
    if getattr(rows, "stopped_by", None):
        sys.exit(128 + int(rows.stopped_by))
    last = rows[-1].get("final_dist_train") if rows else None
    return float("nan") if last is None else float(last)


if __name__ == "__main__":
    main()
