"""Shared helpers for the training-loop tests: small, fast configurations."""
import os

from dgps.config import compose

CONF = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "conf"))

SMALL = ["iterations=2", "horizon=30", "samples=3", "task.policy.iterations=30", "task.policy.batch_size=64",
         "progress=false", "record_stride=10"]


def small_config(*overrides, base=SMALL):
    return compose([*base, *overrides])
