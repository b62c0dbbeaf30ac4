"""Shared helpers for the training-loop tests: small, fast configurations."""
from dgps.config import compose

SMALL = ["iterations=2", "horizon=30", "samples=3", "task.policy.iterations=30", "task.policy.batch_size=64",
         "progress=false", "record_stride=10"]


def small_config(*overrides, base=SMALL):
    return compose([*base, *overrides])
