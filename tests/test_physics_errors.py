"""Bad input raises ValueError naming the argument; non-finite outputs are flagged per element."""
from __future__ import annotations

import logging

import pytest
import torch

from physics import ArmDynamics
from robots import load_robot

F64 = torch.float64


@pytest.fixture(scope="module")
def dyn():
    return ArmDynamics(load_robot("planar3"), dt=0.03, substeps=30)


def good(B=2):
    return torch.zeros(B, 3, dtype=F64), torch.zeros(B, 3, dtype=F64), torch.zeros(B, 3, dtype=F64)


@pytest.mark.parametrize(
    "which, bad, match",
    [
        (0, torch.zeros(2, 4, dtype=F64), r"q must have shape \[B, 3\]"),
        (1, torch.zeros(3, 3, dtype=F64), r"qd must have shape \[2, 3\]"),
        (2, torch.zeros(2, 3, dtype=torch.float32), r"tau must have dtype torch.float64"),
        (0, torch.zeros(2, 3, dtype=F64, device="meta"), r"q must be on device cpu"),
        (1, [[0.0, 0.0, 0.0]] * 2, r"qd must be a torch.Tensor"),
        (2, torch.tensor([[0.0, float("nan"), 0.0], [0.0, 0.0, 0.0]], dtype=F64), r"tau has non-finite.*\[0\]"),
        (0, torch.zeros(0, 3, dtype=F64), r"q must have shape"),
    ],
)
@pytest.mark.parametrize("method", ["step", "linearize"])
def test_bad_inputs_raise(dyn, method, which, bad, match):
    args = list(good())
    args[which] = bad
    with pytest.raises(ValueError, match=match):
        getattr(dyn, method)(*args)


def test_bad_rollout_and_constructor_args(dyn):
    q, qd, _ = good()
    with pytest.raises(ValueError, match=r"torques must have shape \[2, 4, 3\]"):
        dyn.rollout(q, qd, torch.zeros(2, 4, 2, dtype=F64))
    with pytest.raises(ValueError, match="horizon"):
        dyn.rollout(q, qd, lambda t, a, b: a)
    with pytest.raises(ValueError, match=r"torques callback output at t=0"):
        dyn.rollout(q, qd, lambda t, a, b: a[:, :2], horizon=3)
    with pytest.raises(ValueError, match="substeps"):
        ArmDynamics(load_robot("planar3"), dt=0.03, substeps=0)
    with pytest.raises(ValueError, match="dt"):
        ArmDynamics(load_robot("planar3"), dt=-1.0, substeps=3)
    with pytest.raises(ValueError, match="dtype"):
        ArmDynamics(load_robot("planar3"), dt=0.03, substeps=3, dtype=torch.float16)



def test_check_state_and_warp_scalar(dyn):
    """The public validator that rollout code outside the package uses (dgps.task.sampling)."""
    import warp as wp

    q = torch.zeros(2, 3, dtype=F64)
    assert dyn.check_state("q0", q) is not None
    assert torch.equal(dyn.check_state("q0", q, 2), q)
    with pytest.raises(ValueError, match=r"qd0 must have shape \[3, 3\]"):
        dyn.check_state("qd0", q, 3)
    with pytest.raises(ValueError, match=r"q0 has non-finite entries in batch elements \[1\]"):
        dyn.check_state("q0", torch.tensor([[0.0] * 3, [0.0, float("inf"), 0.0]], dtype=F64))
    assert dyn.warp_scalar is wp.float64
    assert ArmDynamics(load_robot("planar3"), dt=0.03, substeps=3,
                       dtype=torch.float32).warp_scalar is wp.float32

def test_nonfinite_output_flagged_per_element(caplog):
    """An element whose state overflows float32 is flagged (and logged); the others are untouched."""
    dyn = ArmDynamics(load_robot("planar3"), dt=0.03, substeps=30, dtype=torch.float32)
    q = torch.tensor([[0.3, 0.7, 0.5]]).repeat(3, 1)
    qd = torch.zeros(3, 3)
    qd[1] = torch.tensor([1e20, -1e20, 1e20])  # centrifugal terms ~ qd^2 overflow float32
    with caplog.at_level(logging.WARNING, logger="physics.dynamics"):
        q1, qd1, bad = dyn.step(q, qd, torch.zeros(3, 3), return_status=True)
    assert bad.tolist() == [False, True, False]
    assert dyn.last_nonfinite.tolist() == [False, True, False]
    assert not torch.isfinite(torch.cat([q1[1], qd1[1]])).all()
    assert torch.isfinite(q1[[0, 2]]).all() and torch.isfinite(qd1[[0, 2]]).all()
    assert "non-finite" in caplog.text
    q_t, qd_t, bad = dyn.rollout(q.clone(), qd.clone(), torch.zeros(3, 4, 3), return_status=True)
    assert bad.tolist() == [False, True, False]
    # a callback rollout keeps going for the healthy elements and keeps the dead one NaN
    q_c, qd_c, bad_c = dyn.rollout(q, qd, lambda t, a, b: torch.zeros_like(a), horizon=4, return_status=True)
    assert bad_c.tolist() == [False, True, False]
    assert torch.isnan(q_c[1, 1:]).all() and torch.isfinite(q_c[[0, 2]]).all()
    torch.testing.assert_close(q_c[[0, 2]], q_t[[0, 2]], rtol=0, atol=1e-6)
