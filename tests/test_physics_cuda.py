"""`ArmDynamics` on CUDA agrees with the CPU (skipped without a CUDA device)."""
from __future__ import annotations

import pytest
import torch

from physics import ArmDynamics
from robots import load_robot

F64 = torch.float64

pytestmark = [
    pytest.mark.cuda,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]


# arm7 is slow (`pytest -m cuda` runs it, `-m "cuda and not slow"` not): its two modules per dtype
# take about 15 of the suite's 18 minutes of CUDA compilation on a fresh machine
# (`python -m bench.cuda_compile`), and planar3 runs the same kernel code on CUDA (build(n, scalar)
# writes one chain for every n: n is an unroll count, joint axes and inertias are data), while
# tests/test_rollout_kernels.py runs arm7's step and EE pose on CUDA (its rollout module)
@pytest.mark.parametrize("name", ["planar3", pytest.param("arm7", marks=pytest.mark.slow)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_cuda_matches_cpu(name, dtype):
    robot = load_robot(name)
    cpu = ArmDynamics(robot, dt=0.03, substeps=30, dtype=dtype)
    gpu = ArmDynamics(robot, dt=0.03, substeps=30, device="cuda", dtype=dtype)
    g = torch.Generator().manual_seed(0)
    n = robot.n_joints
    q = (0.3 * torch.randn(16, n, generator=g, dtype=F64)).to(dtype)
    qd = (0.3 * torch.randn(16, n, generator=g, dtype=F64)).to(dtype)
    tau = torch.randn(16, n, generator=g, dtype=F64).to(dtype)
    tol = dict(rtol=1e-9, atol=1e-10) if dtype == F64 else dict(rtol=1e-3, atol=1e-4)
    for a, b in zip(cpu.step(q, qd, tau), gpu.step(q.cuda(), qd.cuda(), tau.cuda())):
        assert b.device.type == "cuda"
        torch.testing.assert_close(b.cpu(), a, **tol)
    for method in ("forward", "tape"):
        for a, b in zip(cpu.linearize(q, qd, tau, method=method),
                        gpu.linearize(q.cuda(), qd.cuda(), tau.cuda(), method=method)):
            torch.testing.assert_close(b.cpu(), a, **tol)
    T = 20
    taus = tau[:, None].expand(16, T, n).contiguous()
    roll_tol = tol if dtype == F64 else dict(rtol=1e-2, atol=1e-2)  # float32 rounding compounds over T
    for a, b in zip(cpu.rollout(q, qd, taus), gpu.rollout(q.cuda(), qd.cuda(), taus.cuda())):
        torch.testing.assert_close(b.cpu(), a, **roll_tol)
    torch.testing.assert_close(gpu.mass_matrix(q.cuda()).cpu(), cpu.mass_matrix(q), **tol)
    torch.testing.assert_close(gpu.ee_pose(q.cuda()).cpu(), cpu.ee_pose(q), **tol)
    with pytest.raises(ValueError, match="must be on device cuda"):
        gpu.step(q, qd, tau)
