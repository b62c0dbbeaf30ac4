"""The rollout kernels (dgps.task.rollout_kernels): the task's features written for Warp, the fused
linear-Gaussian rollout (`simulate_linear_gaussian`) and the per-step feature rollout
(`simulate_features`) against the torch features (`ReachingTask.pose_state_fn`,
`rotation_log`) and the torch loop (`dgps.task.rollouts.simulate`)."""
import dataclasses
import math

import pytest
import torch
import warp as wp

from dgps.policy.network import GlobalPolicy
from dgps.task.rollout_kernels import build, simulate_features, simulate_linear_gaussian, simulate_mlp
from dgps.task.rollouts import simulate
from dgps.task.sampling import linear_gaussian_action
from dgps.config import compose
from dgps.task.reaching import ReachingTask, rotation_log
from physics import ArmDynamics
from robots import load_robot

F64 = torch.float64
TOL = dict(rtol=1e-12, atol=1e-12)


def _setup(name, B, seed=0, device="cpu"):
    """name: a robot, or "arm7_matrix" (arm7 with task.rotation = "matrix")."""
    robot = name.removesuffix("_matrix")
    sim = ArmDynamics(load_robot(robot), device=device)
    task = ReachingTask.from_config(compose([f"task={robot}"]).task, sim.robot).with_fk(sim.ee_pose, device)
    if name.endswith("_matrix"):
        task = dataclasses.replace(task, rotation="matrix")
    tgt, obs = task.condition_frames(torch.arange(B) % len(task.conditions), F64, device)
    g = torch.Generator().manual_seed(seed)
    q0 = (0.4 * torch.randn(B, sim.n, generator=g, dtype=F64)).to(device)
    qd0 = (0.2 * torch.randn(B, sim.n, generator=g, dtype=F64)).to(device)
    return sim, task, tgt, obs, q0, qd0, g


def _tvlg(B, T, n, dX, g):
    K = 0.1 * torch.randn(B, T, n, dX, generator=g, dtype=F64)
    k = torch.randn(B, T, n, generator=g, dtype=F64)
    chol = 0.3 * torch.eye(n, dtype=F64).expand(B, T, n, n)
    noise = torch.randn(B, T, n, generator=g, dtype=F64)
    offset = k + (chol @ noise.unsqueeze(-1)).squeeze(-1)
    return K, offset, linear_gaussian_action(K, k, chol, noise)


def _same(got, ref, **tol):
    for k in ("x", "u", "q", "qd"):
        torch.testing.assert_close(getattr(got, k), getattr(ref, k), **(tol or TOL), msg=k)
    assert got.finite.tolist() == ref.finite.tolist() and got.fail_step.tolist() == ref.fail_step.tolist()


@pytest.mark.parametrize("name", ["planar3", "arm7", "arm7_matrix"])
def test_fused_linear_gaussian_rollout_equals_the_torch_loop(name):
    sim, task, tgt, obs, q0, qd0, g = _setup(name, 6)
    T = 30
    K, offset, act = _tvlg(6, T, sim.n, task.dX, g)
    ref = simulate(sim, task.pose_state_fn(tgt, obs), q0, qd0, T, act)
    got = simulate_linear_gaussian(sim, task.feature_frames(tgt, obs), q0, qd0, K, offset)
    _same(got, ref)
    assert ref.finite.all()


@pytest.mark.parametrize("name", ["planar3", "arm7", "arm7_matrix"])
def test_feature_rollout_of_a_network_equals_the_torch_loop(name):
    sim, task, tgt, obs, q0, qd0, _ = _setup(name, 5, seed=1)
    torch.manual_seed(0)
    net = GlobalPolicy(task.dX, sim.n)
    act = lambda t, x: net(x).to(F64).detach()  # noqa: E731
    ref = simulate(sim, task.pose_state_fn(tgt, obs), q0, qd0, 25, act)
    got = simulate_features(sim, task.feature_frames(tgt, obs), q0, qd0, 25, act)
    _same(got, ref)


@pytest.mark.parametrize("name,hidden", [("planar3", (40, 40)), ("arm7", (64, 64)), ("arm7_matrix", (64, 64)),
                                         ("planar3", ()),
                                         ("planar3", (7, 5, 9, 6))])
def test_network_rollout_kernel_equals_the_torch_network_to_float32_rounding(name, hidden):
    """simulate_mlp against simulate_features with the same network: the actions equal the torch
    forward pass of the kernel's own states to float32 rounding, and the rollouts stay within it
    over 200 steps (the closed loop does not amplify the rounding)."""
    sim, task, tgt, obs, q0, qd0, _ = _setup(name, 5, seed=6)
    torch.manual_seed(1)
    net = GlobalPolicy(task.dX, sim.n, hidden=hidden)
    with torch.no_grad():  # a standardization that matters
        net.x_mean.uniform_(-0.5, 0.5)
        net.x_std.uniform_(0.5, 3.0)
    layers = net.relu_mlp_layers()
    assert layers is not None and len(layers) == len(hidden) + 1
    frames = task.feature_frames(tgt, obs)
    got = simulate_mlp(sim, frames, q0, qd0, 200, layers, net.x_mean, net.x_std)
    with torch.no_grad():
        u_torch = net(got.x).to(F64)
    scale = u_torch.abs().max()
    torch.testing.assert_close(got.u, u_torch, rtol=0, atol=1e-6 * float(scale))
    f = net.rollout_fn()
    ref = simulate_features(sim, frames, q0, qd0, 200, lambda t, x: f(x).to(F64).detach())
    _same(got, ref, rtol=1e-5, atol=1e-5)
    assert ref.finite.all()


def test_network_rollout_kernel_flags_failures_and_rejects_bad_layers():
    sim, task, tgt, obs, q0, qd0, _ = _setup("planar3", 3, seed=7)
    net = GlobalPolicy(task.dX, sim.n)
    layers = net.relu_mlp_layers()
    frames = task.feature_frames(tgt, obs)
    qd_huge = qd0.clone()
    qd_huge[2] = 1e200
    ro = simulate_mlp(sim, frames, q0, qd_huge, 10, layers, net.x_mean, net.x_std)
    assert ro.fail_step.tolist() == [-1, -1, 0] and torch.isfinite(ro.q).all() and not ro.q[2, 1:].any()
    bad = [(layers[0][0].clone(), layers[0][1].clone())] + layers[1:]
    bad[0][0][0, 0] = float("nan")  # a NaN weight reaches every action (ReLU keeps NaN, as torch's)
    ro = simulate_mlp(sim, frames, q0, qd0, 10, bad, net.x_mean, net.x_std)
    assert ro.fail_step.tolist() == [0, 0, 0]
    with pytest.raises(ValueError, match=r"layers\[1\]: expected W \[out, 40\]"):
        simulate_mlp(sim, frames, q0, qd0, 10, [layers[0], (layers[1][0][:, :30], layers[1][1])] + layers[2:],
                     net.x_mean, net.x_std)
    with pytest.raises(ValueError, match=r"x_mean, x_std: expected \[12\]"):
        simulate_mlp(sim, frames, q0, qd0, 10, layers, net.x_mean[:5], net.x_std)
    with pytest.raises(ValueError, match="layers: expected 1 to 5"):
        simulate_mlp(sim, frames, q0, qd0, 10, layers * 2, net.x_mean, net.x_std)
    # a float64 network or one with other layers is left to the torch path
    assert GlobalPolicy(task.dX, sim.n, dtype=F64).relu_mlp_layers() is None
    net.net[1] = torch.nn.Tanh()
    assert net.relu_mlp_layers() is None


def _warp_features(sim, task, frames, q, qd):
    from dgps.task.rollout_kernels import _frames_wp, _kernels

    kern = _kernels(sim, frames)
    x = q.new_empty(q.shape[0], kern.dX)
    wp.launch(kern.features_kernel, dim=q.shape[0],
              inputs=[sim.warp_model, sim._wp(q), sim._wp(qd), *(w for _, w in _frames_wp(sim, frames, q.shape[0]))],
              outputs=[wp.from_torch(x, dtype=kern.vecx)], device=sim.warp_device)
    return x


@pytest.mark.parametrize("name", ["planar3", "arm7", "arm7_matrix"])
def test_warp_features_equal_the_task_state_over_the_workspace(name):
    """Random joint states, joint angles far outside [-pi, pi] (yaw wrapping) included."""
    sim, task, tgt, obs, _, _, g = _setup(name, 64, seed=2)
    q = 4.0 * torch.randn(64, sim.n, generator=g, dtype=F64)
    qd = torch.randn(64, sim.n, generator=g, dtype=F64)
    x = _warp_features(sim, task, task.feature_frames(tgt, obs), q, qd)
    torch.testing.assert_close(x, task.state(q, qd, target=tgt, obstacle=obs), **TOL)


def _rodrigues(rv):
    th = rv.norm(dim=-1, keepdim=True)
    a = rv / th
    K = torch.zeros(*rv.shape[:-1], 3, 3, dtype=rv.dtype)
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -a[..., 2], a[..., 1], -a[..., 0]
    K = K - K.mT
    s, c = th.sin()[..., None], th.cos()[..., None]
    return torch.eye(3, dtype=rv.dtype) + s * K + (1 - c) * (K @ K)


def test_warp_rotation_log_equals_torch_from_zero_to_pi():
    kern = build(7, wp.float64, False)
    mat33, vec3 = kern.phys.mat33, kern.phys.vec3

    @wp.kernel(enable_backward=False)
    def log_kernel(R: wp.array(dtype=mat33), out: wp.array(dtype=vec3)):
        i = wp.tid()
        out[i] = kern.rotation_log(R[i])

    g = torch.Generator().manual_seed(3)
    axis = torch.randn(15, 3, generator=g, dtype=F64)
    axis = axis / axis.norm(dim=-1, keepdim=True)
    ang = torch.tensor([1e-9, 1e-6, 1e-3, 0.5, 1.5, 2.5, 2.6, 2.8, 3.0, 3.1, 3.14159, math.pi - 1e-7,
                        math.pi - 1e-9, math.pi, 2.0], dtype=F64)
    R = _rodrigues(axis * ang[:, None])
    R[-1] = torch.eye(3, dtype=F64)  # exactly the identity
    out = torch.empty(15, 3, dtype=F64)
    wp.launch(log_kernel, dim=15, inputs=[wp.from_torch(R.contiguous(), dtype=mat33)],
              outputs=[wp.from_torch(out, dtype=vec3)], device="cpu")
    torch.testing.assert_close(out, rotation_log(R), rtol=1e-12, atol=1e-13)


def test_fused_rollout_flags_a_nonfinite_action_and_keeps_the_others():
    sim, task, tgt, obs, q0, qd0, g = _setup("planar3", 4, seed=4)
    T = 12
    K, offset, _ = _tvlg(4, T, sim.n, task.dX, g)
    bad = offset.clone()
    bad[2, 5, 1] = math.nan
    frames = task.feature_frames(tgt, obs)
    ro = simulate_linear_gaussian(sim, frames, q0, qd0, K, bad)
    ref = simulate_linear_gaussian(sim, frames, q0, qd0, K, offset)
    assert ro.finite.tolist() == [True, True, False, True] and ro.fail_step.tolist() == [-1, -1, 5, -1]
    keep = [0, 1, 3]
    for k in ("x", "u", "q", "qd"):
        assert torch.equal(getattr(ro, k)[keep], getattr(ref, k)[keep]), k
        assert torch.isfinite(getattr(ro, k)).all(), k
    assert torch.equal(ro.x[2, :5], ref.x[2, :5]) and not ro.x[2, 5:].any() and not ro.u[2, 5:].any()
    assert torch.equal(ro.q[2, :6], ref.q[2, :6]) and not ro.q[2, 6:].any()
    # the torch loop flags the same step
    act_bad = lambda t, x: (K[:, t] @ x.unsqueeze(-1)).squeeze(-1) + bad[:, t]  # noqa: E731
    _same(ro, simulate(sim, task.pose_state_fn(tgt, obs), q0, qd0, T, act_bad))
    # a state that overflows in the integration from a finite x and u fails at that step, not at
    # the next one (whose x would be non-finite)
    qd_huge = qd0.clone()
    qd_huge[1] = 1e200
    ro = simulate_linear_gaussian(sim, frames, q0, qd_huge, K, offset)
    assert ro.fail_step.tolist() == [-1, 0, -1, -1] and torch.isfinite(ro.x).all()
    act = lambda t, x: (K[:, t] @ x.unsqueeze(-1)).squeeze(-1) + offset[:, t]  # noqa: E731
    _same(ro, simulate(sim, task.pose_state_fn(tgt, obs), q0, qd_huge, T, act))


def test_rollout_kernels_reject_bad_shapes():
    sim, task, tgt, obs, q0, qd0, g = _setup("planar3", 3)
    K, offset, _ = _tvlg(3, 5, sim.n, task.dX, g)
    frames = task.feature_frames(tgt, obs)
    with pytest.raises(ValueError, match=r"K, offset: expected \[B, T, n, dX\] = \[3, T, 3, 12\]"):
        simulate_linear_gaussian(sim, frames, q0, qd0, K[..., :11], offset)
    with pytest.raises(ValueError, match=r"frames\['obstacle_pos'\]: expected shape \[3, 3\]"):
        simulate_linear_gaussian(sim, {**frames, "obstacle_pos": frames["obstacle_pos"][:2]}, q0, qd0, K, offset)
    with pytest.raises(ValueError, match="horizon"):
        simulate_features(sim, frames, q0, qd0, 0, lambda t, x: x[:, :3])
    with pytest.raises(ValueError, match=r"action output must be a tensor \[B, n\] = \[3, 3\]"):
        simulate_features(sim, frames, q0, qd0, 4, lambda t, x: x[:, :2])


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("name", ["planar3", "arm7"])
def test_rollout_kernels_on_cuda_equal_cpu(name):
    T = 20
    sim, task, tgt, obs, q0, qd0, g = _setup(name, 6, seed=5)
    K, offset, _ = _tvlg(6, T, sim.n, task.dX, g)
    cpu = simulate_linear_gaussian(sim, task.feature_frames(tgt, obs), q0, qd0, K, offset)
    simg, taskg, tgtg, obsg, q0g, qd0g, _ = _setup(name, 6, seed=5, device="cuda")
    gpu = simulate_linear_gaussian(simg, taskg.feature_frames(tgtg, obsg), q0g, qd0g, K.cuda(), offset.cuda())
    for k in ("x", "u", "q", "qd"):
        torch.testing.assert_close(getattr(gpu, k).cpu(), getattr(cpu, k), rtol=1e-9, atol=1e-9, msg=k)
    net = GlobalPolicy(task.dX, sim.n).double()
    netg = GlobalPolicy(task.dX, sim.n).double().cuda()
    netg.load_state_dict(net.state_dict())
    cpu = simulate_features(sim, task.feature_frames(tgt, obs), q0, qd0, T, lambda t, x: net(x).detach())
    gpu = simulate_features(simg, taskg.feature_frames(tgtg, obsg), q0g, qd0g, T, lambda t, x: netg(x).detach())
    for k in ("x", "u", "q", "qd"):
        torch.testing.assert_close(getattr(gpu, k).cpu(), getattr(cpu, k), rtol=1e-9, atol=1e-9, msg=k)
    net32 = GlobalPolicy(task.dX, sim.n)
    cpu = simulate_mlp(sim, task.feature_frames(tgt, obs), q0, qd0, T, net32.relu_mlp_layers(), net32.x_mean,
                       net32.x_std)
    net32g = GlobalPolicy(task.dX, sim.n).cuda()
    net32g.load_state_dict(net32.state_dict())
    gpu = simulate_mlp(simg, taskg.feature_frames(tgtg, obsg), q0g, qd0g, T, net32g.relu_mlp_layers(),
                       net32g.x_mean, net32g.x_std)
    for k in ("x", "u", "q", "qd"):
        torch.testing.assert_close(getattr(gpu, k).cpu(), getattr(cpu, k), rtol=1e-5, atol=1e-5, msg=k)
