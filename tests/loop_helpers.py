"""Shared helpers for the training-loop tests: small, fast configurations."""
import os

from hydra import compose, initialize_config_dir

from dgps.config import to_typed

CONF = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "conf"))

SMALL = ["iterations=2", "horizon=30", "samples=3", "task.policy.iterations=30", "task.policy.batch_size=64",
         "progress=false", "record_stride=10"]


def small_config(*overrides, base=SMALL):
    with initialize_config_dir(config_dir=CONF, version_base=None):
        return to_typed(compose(config_name="config", overrides=[*base, *overrides]))
