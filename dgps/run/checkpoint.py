"""A run's checkpoint: what `dgps.run.runner.run` saves after an iteration and loads to resume.

`checkpoint_state` gathers everything the next iteration needs (learners, RNGs, local
controllers, warm starts, the dynamics model's state) with the config and the metrics so far;
`restore_state` puts it back, bitwise (tests/test_resume.py). A checkpoint records
`CHECKPOINT_FORMAT`: `load_for_resume` refuses any other format with one line (a ConfigError),
there is no reading of older layouts. `_check_resumable` refuses a checkpoint of another run.
"""
from __future__ import annotations

import random
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

import dgps.lqg as lqg
from dgps.algo.dualist_bounds import BoundState
from dgps.algo.mdgps import AlgoState
from dgps.config import RUN_CONTROL_FIELDS, Config, ConfigError, flatten
from dgps.run.run_io import load_checkpoint

if TYPE_CHECKING:
    from dgps.algo.components import Components

# The layout of the checkpoint dict and of its config. Bump it whenever either changes (a key
# added or renamed, a config field added or removed): a checkpoint of another format is refused.
CHECKPOINT_FORMAT = 3


def _lg_dict(obj) -> dict | None:
    """LinearGaussianPolicy/-Dynamics/QuadraticCost -> {'type', every field incl. cached factors} (CPU).

    The cached factors (chol, inv_cov, ...) are saved as they are, not recomputed on load: the solver
    may have built them another way, and recomputing would break the bitwise resume."""
    if obj is None:
        return None
    return {"type": type(obj).__name__, **{n: t.detach().cpu() for n, t in obj._all_tensors().items()}}


def _lg_obj(d: dict | None, device):
    """Inverse of `_lg_dict`, on `device`."""
    if d is None:
        return None

    cls = getattr(lqg, d["type"])
    obj = object.__new__(cls)
    for n in cls._tensor_fields + cls._cached_fields:
        object.__setattr__(obj, n, d[n].to(device))
    return obj


def _config_dict(cfg: Config) -> dict:
    return asdict(cfg)


def _to(obj, device):
    """Nested dicts/lists/tuples of tensors moved to `device` (other leaves unchanged)."""
    if torch.is_tensor(obj):
        return obj.to(device)
    if isinstance(obj, dict):
        return {k: _to(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to(v, device) for v in obj)
    return obj


def checkpoint_state(comp: Components, st: AlgoState, optimizer, generator, rows: list) -> dict:
    """Everything the next iteration needs (CPU tensors), plus the config and the metrics so far.

    Network weights and buffers (input standardization, Sigma_theta), Adam state, the supervised
    step's minibatch generator, torch/NumPy/Python (and CUDA) global RNGs, p_i, step multipliers,
    the eta, omega and nu warm starts, last iteration's pbar/p_i/dynamics/cost for the step rule, the dynamics
    model's state (sample buffer and GMM warm start).
    """
    prev = None if st.prev is None else {k: _lg_dict(v) for k, v in st.prev.items()}
    ck = {
        "format": CHECKPOINT_FORMAT, "config": _config_dict(comp.cfg),
        "iteration": st.iteration, "local": _lg_dict(st.local), "step_mult": st.step_mult.cpu(),
        "eta": st.eta.cpu(), "omega": st.omega, "nu": st.nu, "prev": prev,
        "bounds": None if st.bounds is None else st.bounds.as_dict(),
        "policy": _to(comp.policy.state_dict(), "cpu"),
        "optimizer": _to(optimizer.state_dict(), "cpu"),
        "generator": generator.get_state(), "torch_rng": torch.get_rng_state(),
        "numpy_rng": np.random.get_state(), "python_rng": random.getstate(),
        "dynamics_model": _to(st.ahead["model_state"] if st.ahead is not None
                              else comp.dynamics_model.state_dict(), "cpu"), "metrics": rows,
    }
    if comp.device.type == "cuda":
        ck["cuda_rng"] = torch.cuda.get_rng_state_all()
    return ck


def restore_state(comp: Components, ck: dict, optimizer, generator) -> AlgoState:
    """Inverse of `checkpoint_state`: loads learners and RNGs in place, returns the AlgoState."""
    comp.policy.load_state_dict(ck["policy"])
    optimizer.load_state_dict(ck["optimizer"])  # moves the state to the parameters' device
    generator.set_state(ck["generator"])
    torch.set_rng_state(ck["torch_rng"])
    np.random.set_state(ck["numpy_rng"])
    random.setstate(ck["python_rng"])
    # a checkpoint written on the CPU holds no CUDA RNG state (device may change on resume)
    if "cuda_rng" in ck and comp.device.type == "cuda":
        torch.cuda.set_rng_state_all(ck["cuda_rng"])
    comp.dynamics_model.load_state_dict(_to(ck["dynamics_model"], comp.device))
    prev = None if ck["prev"] is None else {k: _lg_obj(v, comp.device) for k, v in ck["prev"].items()}
    return AlgoState(ck["iteration"], _lg_obj(ck["local"], comp.device), ck["step_mult"].cpu(),
                     ck["eta"].cpu(), prev, omega=ck["omega"], nu=ck["nu"],
                     bounds=None if ck["bounds"] is None else BoundState.from_dict(ck["bounds"]))


def _check_resumable(cfg: Config, ck: dict, path: Path) -> None:
    """A checkpoint continues only the run it came from: every field outside RUN_CONTROL_FIELDS must match."""
    old, new = flatten(ck["config"]), flatten(_config_dict(cfg))
    diff = [k for k in sorted(set(old) | set(new))
            if k.split(".")[0] not in RUN_CONTROL_FIELDS and old.get(k) != new.get(k)]
    if diff:
        k = diff[0]
        raise ConfigError(f"config error: {k} = {new.get(k)!r}: the checkpoint {path} was written with "
                          f"{k} = {old.get(k)!r}; resume with the run's own config ({len(diff)} field(s) differ)")


def load_for_resume(path: Path) -> dict:
    """The checkpoint at `path`, refused with a ConfigError when it is unreadable, not a dgps
    checkpoint, or of another format than CHECKPOINT_FORMAT."""
    try:
        ck = load_checkpoint(path)
    except Exception as e:  # noqa: BLE001 - any unpickling problem is a bad file
        raise ConfigError(f"config error: resume: {str(path)!r} is not a readable checkpoint "
                          f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(ck, dict) or "iteration" not in ck or "policy" not in ck:
        raise ConfigError(f"config error: resume: {str(path)!r} is not a dgps checkpoint")
    if ck.get("format") != CHECKPOINT_FORMAT:
        found = f"format {ck['format']!r}" if "format" in ck else "no format number"
        raise ConfigError(f"config error: resume: the checkpoint {str(path)!r} has {found}; this version reads "
                          f"format {CHECKPOINT_FORMAT} only: start a new run (another run directory) instead "
                          "of resuming this one")
    return ck
