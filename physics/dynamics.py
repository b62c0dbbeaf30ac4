"""Batched forward dynamics of a serial revolute chain in Warp, with exact linearization.

`ArmDynamics` holds the model (robot constants on the device, generated kernels: see
`physics/_kernels.py` for the mass-matrix and Newton-Euler bias algorithms), which never changes
after construction; the tape arrays of `linearize` live in per-batch-size workspaces (model/data
split), and the last call's per-element status is kept in `last_nonfinite`.

Integrator: semi-implicit Euler (velocity first, then position with the new velocity) with the
joint damping taken implicitly. Each of the `substeps` substeps of length h = dt / substeps solves

    (M(q) + h D) (qd' - qd) = h (clip(tau) - b(q, qd) - D qd),   q' = q + h qd',

with b = c(q, qd) + g(q) the Coriolis/centrifugal and gravity torques, by a Cholesky solve.
Why this scheme:
- stiffness: the planar arm's damping (0.7 N m s/rad) against distal inertias of ~7e-3 kg m^2
  gives time constants of ~10 ms, below the 0.03 s control step, so explicit Euler diverges at few
  substeps (|1 - h d/m| > 1). Implicit damping multiplies a damped mode by m / (m + h d) < 1 for
  every h: stable at any number of substeps, even one per control step (tested);
- energy: for constant M this is the symplectic Euler method. For the configuration-dependent M
  of an arm the O(h) energy change of one substep cancels exactly (qd^T (M qdd + c + g) -
  qd^T Mdot qd / 2 - dV/dq qd = 0, since Mdot - 2C is skew-symmetric), so one substep changes
  E = 0.5 qd^T M qd + V by O(h^2) and the drift over a time t is bounded by t h max|e2| + O(h^2),
  first order in h (tested: doubling the substeps halves the drift; at 30 substeps it is ~1.3 % of
  the kinetic energy over 3 s for planar3 spinning at 2 rad/s);
- autodiff: the update is explicit apart from one SPD linear solve, so the recorded substeps
  differentiate exactly without an iterative (non-replayable) solver, in reverse mode on a tape
  (`linearize(method="tape")`, the reference) or by forward-mode tangents carried through the
  substeps in one kernel (`method="forward"`, the default: implicit differentiation of the solve,
  inverse-dynamics derivatives by forward-mode Newton-Euler; see `_kernels.substep_tangent`).
The default of 30 substeps matches the original's 1 ms physics step.

Conventions:
- torques are clipped to +-robot.torque_limit before integration (inside every call that
  integrates); the Jacobian of a clipped coordinate with respect to tau is therefore zero;
- joint limits (robot.joint_lower/upper) are hard inelastic stops, checked after every substep: a
  joint past a limit is put on it and its velocity into the limit is set to zero (velocity away
  from the limit is kept). `joint_limits=False` disables them. `linearize` differentiates exactly
  what `step` does, so on a stop the corresponding Jacobian rows are those of the clamp (zero);
- state s = [q; qd] (2n), A = d s_{t+1} / d s_t [B, 2n, 2n], B = d s_{t+1} / d tau [B, 2n, n];
- non-finite *inputs* raise ValueError; non-finite *outputs* (e.g. a blown-up element) are returned
  as they are, flagged per element in `last_nonfinite` [B] bool (and by `return_status=True`), and a
  warning is logged. Elements never affect each other (one thread per environment).
"""
from __future__ import annotations

import contextlib
import logging
import math
from typing import Callable

import numpy as np
import torch
import warp as wp

from physics import _kernels

log = logging.getLogger(__name__)

_WP_SCALAR = {torch.float32: wp.float32, torch.float64: wp.float64}


def _init_warp() -> None:
    wp.init()  # idempotent


class _Workspace:
    """Warp arrays recorded on the tape by `linearize` for one batch size (reused between calls)."""

    def __init__(self, k, B: int, substeps: int, device) -> None:
        def z(dtype):
            return wp.zeros(B, dtype=dtype, device=device, requires_grad=True)

        self.q = [z(k.vecn) for _ in range(substeps + 1)]
        self.qd = [z(k.vecn) for _ in range(substeps + 1)]
        self.tau = z(k.vecn)
        self.tape: wp.Tape | None = None


class ArmDynamics:
    """Forward dynamics, rollouts and exact step Jacobians of a `robots.Robot` serial chain.

    Args:
        robot: a `robots.Robot` (serial chain of revolute joints).
        dt: control step in seconds (planar arm: 0.03).
        substeps: integrator substeps per control step (h = dt / substeps).
        device: torch/Warp device ("cpu", "cuda", "cuda:0"); all tensors in and out live there.
        dtype: torch.float64 (default) or torch.float32.
        joint_limits: enforce robot.joint_lower/upper as inelastic stops (see module docstring).
    """

    max_workspaces = 4  # linearize keeps its tape arrays for this many batch sizes (LRU)

    def __init__(
        self,
        robot,
        dt: float = 0.03,
        substeps: int = 30,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float64,
        joint_limits: bool = True,
    ) -> None:
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite float, got {dt!r}")
        if not (isinstance(substeps, (int, np.integer)) and substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        if dtype not in _WP_SCALAR:
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype}")
        _init_warp()
        self.robot = robot
        self.n = int(robot.n_joints)
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.h = self.dt / self.substeps
        self.dtype = dtype
        self.device = torch.device(device)
        if self.device.type == "cuda" and self.device.index is None:
            self.device = torch.device("cuda", torch.cuda.current_device())
        self.joint_limits = bool(joint_limits)
        self._wp_device = wp.device_from_torch(self.device)
        self._k = _kernels.build(self.n, _WP_SCALAR[dtype])
        self._model = self._make_model(robot)
        self.torque_limit = torch.as_tensor(robot.torque_limit_np, dtype=dtype, device=self.device)
        self.joint_damping = torch.as_tensor(robot.joint_damping_np, dtype=dtype, device=self.device)
        self._workspaces: dict[int, _Workspace] = {}
        self._last_nonfinite: torch.Tensor | None = None

    # ------------------------------------------------------------------ construction
    def _make_model(self, robot):
        k, n, dev = self._k, self.n, self._wp_device
        npdt = np.float64 if self.dtype == torch.float64 else np.float32

        def shaped(name, value, shape, allow_inf=False):
            a = np.asarray(value, dtype=np.float64)
            if a.shape != shape:
                raise ValueError(f"robot.{name} must have shape {shape}, got {a.shape}")
            if np.isnan(a).any() or (not allow_inf and np.isinf(a).any()):
                raise ValueError(f"robot.{name} must be finite{' or +-inf' if allow_inf else ''}")
            return a

        origin = shaped("joint_origin", robot.joint_origin, (n, 4, 4))
        axis = shaped("joint_axis", robot.joint_axis, (n, 3))
        if not np.allclose(np.linalg.norm(axis, axis=1), 1.0, atol=1e-9):
            raise ValueError("robot.joint_axis rows must be unit vectors")
        m = k.Model()
        m.rot0 = wp.array(origin[:, :3, :3].astype(npdt), dtype=k.mat33, device=dev)
        m.pos0 = wp.array(origin[:, :3, 3].astype(npdt), dtype=k.vec3, device=dev)
        m.axis = wp.array(axis.astype(npdt), dtype=k.vec3, device=dev)
        m.mass = wp.array(shaped("body_mass", robot.body_mass, (n,)).astype(npdt), dtype=k.scalar, device=dev)
        m.com = wp.array(shaped("body_com", robot.body_com, (n, 3)).astype(npdt), dtype=k.vec3, device=dev)
        m.inertia = wp.array(
            shaped("body_inertia", robot.body_inertia, (n, 3, 3)).astype(npdt), dtype=k.mat33, device=dev
        )
        m.damping = wp.array(shaped("joint_damping", robot.joint_damping_np, (n,)).astype(npdt), dtype=k.scalar, device=dev)
        m.tau_lim = wp.array(shaped("torque_limit", robot.torque_limit_np, (n,)).astype(npdt), dtype=k.scalar, device=dev)
        lo = shaped("joint_lower", robot.joint_lower, (n,), allow_inf=True)
        hi = shaped("joint_upper", robot.joint_upper, (n,), allow_inf=True)
        if np.any(lo >= hi):
            raise ValueError("robot.joint_lower must be below robot.joint_upper for every joint")
        if np.any(shaped("body_mass", robot.body_mass, (n,)) < 0):
            raise ValueError("robot.body_mass must be >= 0")
        if not self.joint_limits:
            lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
        m.q_lo = wp.array(lo.astype(npdt), dtype=k.scalar, device=dev)
        m.q_hi = wp.array(hi.astype(npdt), dtype=k.scalar, device=dev)
        m.gravity = k.vec3(*shaped("gravity", robot.gravity, (3,)).tolist())
        ee = shaped("ee_offset", robot.ee_offset, (4, 4))
        m.ee_rot = k.mat33(*ee[:3, :3].reshape(-1).tolist())
        m.ee_pos = k.vec3(*ee[:3, 3].tolist())
        return m

    # ------------------------------------------------------------------ Warp parts
    # for kernels outside this package that call this chain's Warp functions (dgps.task.rollout_kernels)
    @property
    def kernels(self):
        """The chain's Warp types, functions and kernels (`physics._kernels.build(n, scalar)`)."""
        return self._k

    @property
    def warp_model(self):
        """The robot as the kernels' `Model` struct (on `warp_device`)."""
        return self._model

    @property
    def warp_device(self):
        return self._wp_device

    @property
    def warp_scalar(self):
        """The kernels' scalar type (wp.float32 or wp.float64, from `dtype`)."""
        return _WP_SCALAR[self.dtype]

    def check_state(self, name: str, x, batch: int | None = None) -> torch.Tensor:
        """Validate a [B, n] state tensor as the simulator's own entry points do (torch tensor,
        dtype, device, shape, finite), naming `name` in the error; returns it contiguous."""
        return self._check(name, x, batch)

    def stream(self):
        """Context to launch on: torch's current CUDA stream of `device` (a no-op on the CPU)."""
        return self._stream()

    # ------------------------------------------------------------------ helpers
    def _stream(self):
        if self.device.type == "cuda":
            return wp.ScopedStream(wp.stream_from_torch(self.device))
        return contextlib.nullcontext()

    def _check(self, name: str, x, batch: int | None, lead: tuple = ()) -> torch.Tensor:
        """Validate a [B, *lead, n] tensor (torch, dtype, device, shape, finite); returns it contiguous."""
        exp = "[" + ", ".join(["B" if batch is None else str(batch), *map(str, lead), str(self.n)]) + "]"
        if not isinstance(x, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor of shape {exp}, got {type(x).__name__}")
        if x.dtype != self.dtype:
            raise ValueError(f"{name} must have dtype {self.dtype}, got {x.dtype}")
        if x.device != self.device:
            raise ValueError(f"{name} must be on device {self.device}, got {x.device}")
        ok = x.ndim == 2 + len(lead) and tuple(x.shape[1:-1]) == tuple(lead) and x.shape[-1] == self.n
        if not ok or (batch is not None and x.shape[0] != batch) or x.shape[0] == 0:
            raise ValueError(f"{name} must have shape {exp} with B >= 1, got {list(x.shape)}")
        if not bool(torch.isfinite(x).all()):
            bad = (~torch.isfinite(x.reshape(x.shape[0], -1))).any(dim=1).nonzero().flatten().tolist()
            raise ValueError(f"{name} has non-finite entries in batch elements {bad[:10]}")
        return x.detach().contiguous()

    def _wp(self, t: torch.Tensor):
        return wp.from_torch(t, dtype=self._k.vecn, requires_grad=False)

    def _flag(self, *outs: torch.Tensor) -> torch.Tensor:
        bad = torch.zeros(outs[0].shape[0], dtype=torch.bool, device=self.device)
        for o in outs:
            bad |= ~torch.isfinite(o.reshape(o.shape[0], -1)).all(dim=1)
        self._last_nonfinite = bad
        if bool(bad.any()):
            log.warning("ArmDynamics: %d of %d batch elements became non-finite", int(bad.sum()), bad.numel())
        return bad

    @property
    def last_nonfinite(self) -> torch.Tensor | None:
        """[B] bool: elements whose last `step`/`rollout`/`linearize` output was non-finite."""
        return self._last_nonfinite

    # ------------------------------------------------------------------ public API
    def step(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, return_status: bool = False):
        """One control step (all substeps). q, qd, tau [B, n] -> (q_next, qd_next) [B, n].

        With return_status=True also returns the [B] bool non-finite flags.
        """
        q = self._check("q", q, None)
        B = q.shape[0]
        qd = self._check("qd", qd, B)
        tau = self._check("tau", tau, B)
        q_out = torch.empty_like(q)
        qd_out = torch.empty_like(qd)
        with self._stream():
            wp.launch(
                self._k.step_kernel,
                dim=B,
                inputs=[self._model, self._wp(q), self._wp(qd), self._wp(tau), self._k.scalar(self.h), self.substeps],
                outputs=[self._wp(q_out), self._wp(qd_out)],
                device=self._wp_device,
            )
        bad = self._flag(q_out, qd_out)
        return (q_out, qd_out, bad) if return_status else (q_out, qd_out)

    def rollout(
        self,
        q0: torch.Tensor,
        qd0: torch.Tensor,
        torques: torch.Tensor | Callable[[int, torch.Tensor, torch.Tensor], torch.Tensor],
        horizon: int | None = None,
        return_status: bool = False,
    ):
        """Batched multi-step simulation.

        Args:
            q0, qd0: [B, n] initial state.
            torques: either a tensor [B, T, n] of commanded torques (one Warp launch for the whole
                rollout), or a callback f(t, q_t, qd_t) -> tau_t [B, n] called at t = 0..T-1
                (then `horizon` = T is required): `closed_loop` with each torque validated, and an
                element that went non-finite NaN from then on (the others go on; the callback
                sees it held at zero state).
        Returns:
            q [B, T+1, n], qd [B, T+1, n] with q[:, 0] = q0 (and [B] non-finite flags if asked).
            The commanded (unclipped) torques are kept in `self.last_torques` [B, T, n] (useful for a
            callback); the simulator clips them to +-torque_limit.
        """
        q0 = self._check("q0", q0, None)
        B = q0.shape[0]
        qd0 = self._check("qd0", qd0, B)
        if callable(torques):
            if not (isinstance(horizon, int) and horizon >= 1):
                raise ValueError(f"horizon must be an int >= 1 when torques is a callback, got {horizon!r}")

            def controller(t, q, qd, pose):  # validated every step (`closed_loop` does not)
                return self._check(f"torques callback output at t={t}", torques(t, q, qd), B)

            out = self.closed_loop(q0, qd0, horizon, controller)
            q_traj, qd_traj, fail = out["q"], out["qd"], out["fail_step"]
            if bool((fail >= 0).any()):  # a dead element's rows after its failing step read NaN
                rows = torch.arange(horizon + 1, device=self.device)
                dead = ((fail >= 0)[:, None] & (rows[None] > fail[:, None]))[..., None]
                q_traj = torch.where(dead, torch.nan, q_traj)
                qd_traj = torch.where(dead, torch.nan, qd_traj)
            self.last_torques = out["tau"]
        else:
            if not isinstance(torques, torch.Tensor) or torques.ndim != 3 or torques.shape[1] < 1:
                raise ValueError(f"torques must be a tensor [B, T, n] = [{B}, T>=1, {self.n}] or a callback")
            T = torques.shape[1]
            if horizon is not None and horizon != T:
                raise ValueError(f"horizon={horizon} does not match torques.shape[1]={T}")
            tau = self._check("torques", torques, B, lead=(T,))
            q_traj = q0.new_empty(B, T + 1, self.n)
            qd_traj = q0.new_empty(B, T + 1, self.n)
            q_traj[:, 0], qd_traj[:, 0] = q0, qd0
            vec = self._k.vecn
            with self._stream():
                wp.launch(
                    self._k.rollout_kernel,
                    dim=B,
                    inputs=[self._model, wp.from_torch(tau, dtype=vec), self._k.scalar(self.h), self.substeps, T],
                    outputs=[wp.from_torch(q_traj, dtype=vec), wp.from_torch(qd_traj, dtype=vec)],
                    device=self._wp_device,
                )
            self.last_torques = tau
        bad = self._flag(q_traj, qd_traj)
        return (q_traj, qd_traj, bad) if return_status else (q_traj, qd_traj)

    def closed_loop(self, q0: torch.Tensor, qd0: torch.Tensor, horizon: int,
                    controller: Callable[[int, torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
                    ) -> dict[str, torch.Tensor]:
        """Closed-loop rollout at low per-step cost: controller(t, q_t, qd_t, pose_t) -> tau_t.

        q0, qd0 [B, n]; the controller gets [B, n], [B, n] and the EE poses [B, 4, 4] (read-only
        views, valid after the call) and returns commanded torques [B, n]. Per step there is one
        recorded Warp launch (`Launch`, only its step index changes) that integrates and computes
        the next EE pose, and no host synchronization or validation: an element whose torque or
        new state is non-finite gets its step in fail_step and is held at zero state afterwards
        (its later rows are zeros; other elements are unaffected).
        Returns {"q", "qd": [B, T+1, n], "pose": [B, T+1, 4, 4], "tau": [B, T, n] (commanded,
        unclipped), "fail_step": [B] long, -1 where the element never failed}.
        """
        q0 = self._check("q0", q0, None)
        B = q0.shape[0]
        qd0 = self._check("qd0", qd0, B)
        if not (isinstance(horizon, int) and horizon >= 1):
            raise ValueError(f"horizon must be an int >= 1, got {horizon!r}")
        T, n, vec, dev = horizon, self.n, self._k.vecn, self._wp_device
        # time-major buffers: step t's rows are contiguous [B, n] blocks
        q_tm = q0.new_empty(T + 1, B, n)
        qd_tm = q0.new_empty(T + 1, B, n)
        pose_tm = q0.new_empty(T + 1, B, 4, 4)
        tau_tm = q0.new_zeros(T, B, n)
        fail = torch.full((B,), -1, dtype=torch.int32, device=self.device)
        q_tm[0], qd_tm[0] = q0, qd0
        with self._stream():
            wp.launch(self._k.ee_pose_kernel, dim=B, inputs=[self._model, self._wp(q0)],
                      outputs=[wp.from_torch(pose_tm[0], dtype=self._k.mat44)], device=dev)
            cmd = wp.launch(
                self._k.closed_loop_step_kernel, dim=B,
                inputs=[self._model, 0, self._k.scalar(self.h), self.substeps,
                        wp.from_torch(tau_tm, dtype=vec), wp.from_torch(q_tm, dtype=vec),
                        wp.from_torch(qd_tm, dtype=vec), wp.from_torch(pose_tm, dtype=self._k.mat44),
                        wp.from_torch(fail)],
                device=dev, record_cmd=True)
            for t in range(T):
                tau = controller(t, q_tm[t], qd_tm[t], pose_tm[t])
                if t == 0 and (not isinstance(tau, torch.Tensor) or tuple(tau.shape) != (B, n)):
                    raise ValueError(f"controller output must be a tensor [B, n] = [{B}, {n}], got "
                                     f"{getattr(tau, 'shape', type(tau).__name__)}")
                tau_tm[t].copy_(tau)
                cmd.set_param_by_name("t", t)
                cmd.launch()
        out = {"q": q_tm, "qd": qd_tm, "pose": pose_tm, "tau": tau_tm}
        out = {k: v.transpose(0, 1).contiguous() for k, v in out.items()}
        out["fail_step"] = fail.long()
        self._last_nonfinite = fail >= 0
        return out

    def linearize(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, return_step: bool = False,
                  method: str = "forward"):
        """Exact Jacobians of `step`.

        q, qd, tau [B, n] -> A [B, 2n, 2n] = d[q'; qd'] / d[q; qd], B [B, 2n, n] = d[q'; qd'] / d tau.
        With return_step=True also returns (q_next, qd_next) [B, n] (equal to `step`).

        method="forward" (default): forward-mode tangents in one Warp launch, one thread per
        element: the state and its [2n, 3n] tangent (d/dq, d/dqd, d/dtau) go through every
        substep together; per substep the tangent is pushed through the implicit-Euler solve by
        implicit differentiation, with the inverse-dynamics derivatives from forward-mode
        recursive Newton-Euler (`_kernels.substep_tangent`). Equal to "tape" to round-off.
        method="tape": Warp reverse-mode autodiff over all recorded substeps (the reference): one
        forward recording and 2n backward passes, each for the whole batch at once (row r of
        every element's Jacobian comes from seeding output coordinate r with ones everywhere; the
        environments are independent, so the seeds do not mix).
        """
        if method not in ("forward", "tape"):
            raise ValueError(f"method must be 'forward' or 'tape', got {method!r}")
        q = self._check("q", q, None)
        Bn = q.shape[0]
        qd = self._check("qd", qd, Bn)
        tau = self._check("tau", tau, Bn)
        n, S = self.n, self.substeps
        if method == "forward":
            q_next = torch.empty_like(q)
            qd_next = torch.empty_like(qd)
            J = q.new_empty(Bn, 2 * n, 3 * n)
            with self._stream():
                wp.launch(
                    self._k.linearize_kernel,
                    dim=Bn,
                    inputs=[self._model, self._wp(q), self._wp(qd), self._wp(tau), self._k.scalar(self.h), S],
                    outputs=[self._wp(q_next), self._wp(qd_next), wp.from_torch(J)],
                    device=self._wp_device,
                )
            A, Bm = J[:, :, : 2 * n].contiguous(), J[:, :, 2 * n :].contiguous()  # as the tape's
            self._flag(q_next, qd_next, A, Bm)
            return (A, Bm, q_next, qd_next) if return_step else (A, Bm)
        ws = self._workspaces.pop(Bn, None)
        if ws is None:
            ws = _Workspace(self._k, Bn, S, self._wp_device)
            while len(self._workspaces) >= self.max_workspaces:  # drop the least recently used
                self._workspaces.pop(next(iter(self._workspaces)))
        self._workspaces[Bn] = ws  # (re)insert as most recently used
        A = q.new_empty(Bn, 2 * n, 2 * n)
        Bm = q.new_empty(Bn, 2 * n, n)
        h = self._k.scalar(self.h)
        with self._stream():
            wp.copy(ws.q[0], self._wp(q))
            wp.copy(ws.qd[0], self._wp(qd))
            wp.copy(ws.tau, self._wp(tau))
            tape = wp.Tape()
            with tape:
                for s in range(S):
                    wp.launch(
                        self._k.substep_kernel,
                        dim=Bn,
                        inputs=[self._model, ws.q[s], ws.qd[s], ws.tau, h],
                        outputs=[ws.q[s + 1], ws.qd[s + 1]],
                        device=self._wp_device,
                    )
            seed = torch.zeros(Bn, n, dtype=self.dtype, device=self.device)
            seed_wp = self._wp(seed)
            g_q = wp.to_torch(ws.q[0].grad)
            g_qd = wp.to_torch(ws.qd[0].grad)
            g_tau = wp.to_torch(ws.tau.grad)
            tape.zero()
            for r in range(2 * n):
                seed.zero_()
                seed[:, r % n] = 1.0
                out = ws.q[S] if r < n else ws.qd[S]
                tape.backward(grads={out: seed_wp})
                A[:, r, :n] = g_q
                A[:, r, n:] = g_qd
                Bm[:, r, :] = g_tau
                tape.zero()
            q_next = wp.to_torch(ws.q[S]).clone()
            qd_next = wp.to_torch(ws.qd[S]).clone()
        self._flag(q_next, qd_next, A, Bm)
        return (A, Bm, q_next, qd_next) if return_step else (A, Bm)

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor:
        """Joint-space mass matrix M(q) [B, n, n]."""
        return self._terms(q, torch.zeros_like(q) if isinstance(q, torch.Tensor) else q)[0]

    def bias(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """Bias torques c(q, qd) + g(q) [B, n] (inverse dynamics at qdd = 0, no damping)."""
        return self._terms(q, qd)[1]

    def energy(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """Total mechanical energy 0.5 qd^T M qd + V(q) [B], V = -sum_i m_i gravity . c_i."""
        return self._terms(q, qd)[2]

    def _terms(self, q, qd):
        q = self._check("q", q, None)
        B = q.shape[0]
        qd = self._check("qd", qd, B)
        M = q.new_empty(B, self.n, self.n)
        b = torch.empty_like(q)
        E = q.new_empty(B)
        with self._stream():
            wp.launch(
                self._k.terms_kernel,
                dim=B,
                inputs=[self._model, self._wp(q), self._wp(qd)],
                outputs=[wp.from_torch(M, dtype=self._k.matn), self._wp(b), wp.from_torch(E)],
                device=self._wp_device,
            )
        return M, b, E

    def ee_pose(self, q: torch.Tensor) -> torch.Tensor:
        """End-effector pose in the base frame by Warp forward kinematics, [B, 4, 4]."""
        q = self._check("q", q, None)
        out = q.new_empty(q.shape[0], 4, 4)
        with self._stream():
            wp.launch(
                self._k.ee_pose_kernel,
                dim=q.shape[0],
                inputs=[self._model, self._wp(q)],
                outputs=[wp.from_torch(out, dtype=self._k.mat44)],
                device=self._wp_device,
            )
        return out
