"""Entry point: `python -m dgps.train task=planar3 algo=dmdgps dynamics=fitted seed=0` (or `dgps-train`).

Hydra composes conf/config.yaml; dgps.config validates it; dgps.mdgps.run trains and writes the run
directory (resolved config, metrics.csv, checkpoints/, rollouts.rrd, figures/).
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
    """Parallel launchers run jobs in separate processes: give each its own Warp kernel cache."""
    from hydra.core.hydra_config import HydraConfig

    hc = HydraConfig.get()
    target = str(hc.launcher.get("_target_", ""))
    if "joblib" in target or "submitit" in target:
        base = os.environ.get("WARP_CACHE_PATH", str(Path.home() / ".cache" / "warp"))
        os.environ["WARP_CACHE_PATH"] = str(Path(base) / f"job{hc.job.num}")


@hydra.main(config_path=CONF_DIR, config_name="config", version_base=None)
def main(cfg: DictConfig) -> float:
    from hydra.core.hydra_config import HydraConfig

    from dgps.config import ConfigError, to_typed

    try:
        typed = to_typed(cfg)
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        sys.exit(2)
    _isolate_warp_cache()
    from dgps.mdgps import run

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    from omegaconf import OmegaConf

    (run_dir / "config_resolved.yaml").write_text(OmegaConf.to_yaml(OmegaConf.structured(typed)))
    rows = run(typed, run_dir)
    log.info("run directory: %s", run_dir)
    return float(rows[-1]["final_dist_train"]) if rows else float("nan")


if __name__ == "__main__":
    main()
