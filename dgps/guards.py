"""Numerical guards and the crash-test hook of the training loop.

- `find_nonfinite(obj)`: paths of every NaN/Inf inside nested dicts/lists/tensors/floats, so a
  checkpoint or a network is refused *before* it is written (`NonFiniteError` names the path).
- `clean_metrics(row)`: non-finite float metrics become None (an empty CSV cell), never NaN.
- `mean_expansion_over_usable(cost, samples)`: the cost expansion averaged over usable samples only.
- `test_hook(point, iteration)`: the fault-injection hook of the resume tests (see below).

Test hook. With the environment variable DGPS_TEST_KILL_AT="iteration=1,phase=dual_solve" the
process sends itself SIGKILL when the loop reaches that point of that iteration (0-based, as the
`iteration` metric). Points: the loop's phase names ("sampling", "dynamics_fit", "cost_expansion",
"pbar_fit", "good_bad", "step_size", "dual_solve", "supervised", "evaluation", "logging"), reached at
the start of the phase, plus "metrics_write" (after metrics.csv got the row), "checkpoint_write"
(the checkpoint's temporary file is written and synced, the rename to last.pt not yet done) and
"checkpointed" (after the rename). ",step=S" moves the kill inside the phase, to control step S
of the rollout running in it (sampling or evaluation: truly mid-sampling). An optional
",signal=TERM" (or INT) sends that signal instead, to test the graceful stop. Unset (the normal
case) the hook costs one environment lookup per phase and per rollout step.
"""
from __future__ import annotations

import math
import os
import signal
import threading
from typing import Any

import torch

KILL_ENV = "DGPS_TEST_KILL_AT"


class NonFiniteError(RuntimeError):
    """A NaN or Inf was about to reach the network, a checkpoint or the metrics."""


def find_nonfinite(obj: Any, path: str = "", limit: int = 10) -> list[str]:
    """Paths ('a.b[2]') of non-finite floating tensors/floats inside obj (at most `limit`)."""
    out: list[str] = []

    def walk(o: Any, p: str) -> None:
        if len(out) >= limit:
            return
        if torch.is_tensor(o):
            if (o.is_floating_point() or o.is_complex()) and not bool(torch.isfinite(o).all()):
                out.append(p or "<tensor>")
        elif isinstance(o, float):
            if not math.isfinite(o):
                out.append(p or "<float>")
        elif isinstance(o, dict):
            for k, v in o.items():
                walk(v, f"{p}.{k}" if p else str(k))
        elif isinstance(o, (list, tuple)):
            for i, v in enumerate(o):
                walk(v, f"{p}[{i}]")

    walk(obj, path)
    return out


def assert_finite(obj: Any, what: str) -> None:
    """Raise NonFiniteError naming `what` and the first offending entries."""
    bad = find_nonfinite(obj)
    if bad:
        raise NonFiniteError(f"{what}: non-finite values at {', '.join(bad)}")


def clean_metrics(row: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """Row with non-finite floats replaced by None (written as an empty cell); also their names."""
    clean, bad = {}, []
    for k, v in row.items():
        if isinstance(v, float) and not math.isfinite(v):
            clean[k] = None
            bad.append(k)
        else:
            clean[k] = v
    return clean, bad


def mean_expansion_over_usable(cost_model: Any, samples: Any):
    """Quadratic cost [M, T, ...] averaged over each condition's usable samples only.

    cost_model: a `dgps.cost.ReachingCost`; samples: a `SampleBatch` [M, N, T, ...]. A failed
    sample's frozen (zeroed) states would otherwise pull the expansion towards the origin. A
    condition with no usable sample gets the plain mean (its update is then meaningless anyway and
    the dynamics fit refuses it).
    """
    from dgps.lqg import QuadraticCost

    ok = samples.usable()  # [M, N]
    if bool(ok.all()):
        return cost_model.expand(samples.x, samples.u)
    e = cost_model.expand(samples.x.nan_to_num(), samples.u.nan_to_num(), per_sample=True)
    use = torch.where(ok.any(1, keepdim=True), ok, torch.ones_like(ok))  # [M, N]
    w = use.to(e.L.dtype) / use.sum(1, keepdim=True)

    def avg(t: torch.Tensor) -> torch.Tensor:  # [M, N, T, ...] -> [M, T, ...]
        shape = (*use.shape, *([1] * (t.dim() - 2)))
        return (w.view(shape) * torch.where(use.view(shape), t, torch.zeros_like(t))).sum(1)

    return QuadraticCost(avg(e.L), avg(e.l), avg(e.c))


_fired: set[str] = set()


def _parse_hook(spec: str) -> dict[str, str]:
    out = {}
    for part in spec.split(","):
        if "=" not in part:
            raise ValueError(f"{KILL_ENV}: expected 'iteration=K,phase=NAME[,signal=KILL|TERM|INT]', got {spec!r}")
        k, v = part.split("=", 1)
        out[k.strip()] = v.strip()
    if "iteration" not in out or "phase" not in out:
        raise ValueError(f"{KILL_ENV}: needs iteration= and phase=, got {spec!r}")
    return out


# the point each thread last reached: the pipeline thread samples the next iteration while the
# main thread is in the supervised step
_where = threading.local()


def _fire(spec: str, h: dict[str, str]) -> None:
    _fired.add(spec)
    os.kill(os.getpid(), getattr(signal, "SIG" + h.get("signal", "KILL").upper()))


def test_hook(point: str, iteration: int) -> None:
    """Fault injection for the resume tests (module docstring); a no-op unless DGPS_TEST_KILL_AT is set."""
    spec = os.environ.get(KILL_ENV)
    if not spec:
        return
    h = _parse_hook(spec)
    _where.iteration, _where.phase = int(iteration), point
    if h["phase"] != point or int(h["iteration"]) != int(iteration) or spec in _fired or "step" in h:
        return
    _fire(spec, h)


def test_hook_step(t: int) -> None:
    """The ',step=S' variant of `test_hook`, called by rollouts at every control step t."""
    spec = os.environ.get(KILL_ENV)
    if not spec:
        return
    h = _parse_hook(spec)
    it, phase = getattr(_where, "iteration", None), getattr(_where, "phase", None)
    if "step" not in h or spec in _fired or h["phase"] != phase or it is None \
            or int(h["iteration"]) != it or int(h["step"]) != t:
        return
    _fire(spec, h)


test_hook.__test__ = False  # not pytest tests despite the names
test_hook_step.__test__ = False
