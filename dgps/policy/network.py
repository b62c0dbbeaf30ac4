"""Global policy pi_theta: MLP, input standardization, supervised step (paper eq. 13), covariance.

The network runs in float32 by default (the supervised step is the loop's biggest cost); the
linearization (dgps.policy.linearize) evaluates it and converts outputs to float64.
The eq. 13 objective, KL(pi_theta || p) summed over sample states, splits into a mean term
(mu_theta(x) - mu_p(x))' C_p^-1 (mu_theta(x) - mu_p(x)) minimized by Adam over theta and a
covariance term minimized in closed form by Sigma_theta = (mean of C_p^-1)^-1 (full) or, for a
diagonal Sigma_theta, 1 / diag(mean of C_p^-1).
"""
from __future__ import annotations

import math
import warnings
from typing import Protocol, Sequence

import torch
from torch import nn

from dgps.algo.good_bad import drop_worst_mask
from dgps.lqg import LinearGaussianPolicy
from dgps.policy.packed_adam import (cuda_graph, graphed_adam_loop, layer_blocks, minibatches as _minibatches,
                                     packed_adam_loop, stacked_adam_loop)
from dgps.task.sampling import SampleBatch
from dgps.policy.worker import WorkerExited

__all__ = ["GlobalPolicy", "eq13_loss", "supervised_step", "closed_form_covariance",
           "supervised_targets", "supervised_steps", "make_optimizer", "SupervisedTrainer", "PlainAdamTrainer",
           "PackedAdamTrainer", "supervised_trainer"]


class GlobalPolicy(nn.Module):
    """mu_theta(x) = MLP((x - x_mean) / x_std); x [..., dX] -> [..., dU].

    hidden: widths of the ReLU layers (paper: (40, 40) planar, (64, 64) 7-DoF).
    Buffers (saved in the state_dict): x_mean [dX], x_std [dX], standardized (bool, set once by
    `set_standardization`), action_cov [dU, dU] (Sigma_theta, set by the caller after the
    closed-form fit; identity until then).
    """

    def __init__(self, dX: int, dU: int, hidden: Sequence[int] = (40, 40),
                 dtype: torch.dtype = torch.float32, device: torch.device | str | None = None):
        super().__init__()
        if dX < 1 or dU < 1 or any(h < 1 for h in hidden):
            raise ValueError(f"dX, dU, hidden: must be positive, got {dX}, {dU}, {tuple(hidden)}")
        self.dX, self.dU, self.hidden = dX, dU, tuple(int(h) for h in hidden)
        layers: list[nn.Module] = []
        width = dX
        for h in self.hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, dU))
        self.net = nn.Sequential(*layers).to(device=device, dtype=dtype)
        self.register_buffer("x_mean", torch.zeros(dX, dtype=dtype, device=device))
        self.register_buffer("x_std", torch.ones(dX, dtype=dtype, device=device))
        self.register_buffer("standardized", torch.tensor(False, device=device))
        self.register_buffer("action_cov", torch.eye(dU, dtype=torch.float64, device=device))

    @torch.no_grad()
    def set_standardization(self, x: torch.Tensor, min_std: float = 1e-3, force: bool = False) -> None:
        """Compute the input mean/std once from states x [..., dX] (no-op if already set, unless force).

        Each std is floored at `min_std` x the largest one (and at 1e-8) so constant inputs stay finite.
        """
        if bool(self.standardized) and not force:
            return
        x = x.reshape(-1, self.dX).to(torch.float64)
        x = x[torch.isfinite(x).all(-1)]
        if x.shape[0] < 1:
            raise ValueError("x: need at least one finite state to standardize inputs")
        mean = x.mean(0)
        std = x.std(0, correction=0)
        std = torch.maximum(std, (min_std * std.max()).clamp_min(1e-8))
        self.x_mean.copy_(mean.to(self.x_mean))
        self.x_std.copy_(std.to(self.x_std))
        self.standardized.fill_(True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dt = self.x_mean.dtype
        return self.net((x.to(dt) - self.x_mean) / self.x_std)

    def relu_mlp_layers(self) -> list[tuple[torch.Tensor, torch.Tensor]] | None:
        """[(W, b), ...] of the linear layers when the network is exactly Linear, ReLU, ...,
        Linear in float32 (what the Warp rollout kernel evaluates, `dgps.task.rollout_kernels.simulate_mlp`);
        None for anything else (a subclass's other layers, float64)."""
        mods = list(self.net)
        plain = (len(mods) % 2 == 1 and all(isinstance(m, nn.Linear) for m in mods[::2])
                 and all(type(m) is nn.ReLU for m in mods[1::2]))
        if not plain or self.param_dtype != torch.float32 or type(self).forward is not GlobalPolicy.forward:
            return None
        return [(m.weight, m.bias) for m in mods[::2]]

    def rollout_fn(self):
        """fn(x) = self(x) for the per-step use of rollouts: the same ops (linear, relu) on the
        current parameters, without nn.Module's call machinery around each layer (about half the
        forward's time at a batch of 5). Valid until the parameters are replaced."""
        layers = [(m.weight, m.bias) for m in self.net if isinstance(m, nn.Linear)]
        last = len(layers) - 1
        mean, std, dt = self.x_mean, self.x_std, self.x_mean.dtype
        linear = torch.nn.functional.linear

        def fn(x: torch.Tensor) -> torch.Tensor:
            h = (x.to(dt) - mean) / std
            for i, (w, b) in enumerate(layers):
                h = linear(h, w, b)
                if i < last:
                    h = torch.relu(h)
            return h

        return fn

    @property
    def param_dtype(self) -> torch.dtype:
        return self.x_mean.dtype


def eq13_loss(policy: nn.Module, x: torch.Tensor, mu_target: torch.Tensor, precision: torch.Tensor
              ) -> torch.Tensor:
    """Mean over S states of (mu_theta(x) - mu)' P (mu_theta(x) - mu).

    x [S, dX], mu_target [S, dU], precision [S, dU, dU] -> scalar (graph kept for autograd).
    """
    d = policy(x) - mu_target.to(x.dtype)
    return torch.einsum("si,sij,sj->s", d, precision.to(x.dtype), d).mean()


def supervised_step(policy: GlobalPolicy, x: torch.Tensor, mu_target: torch.Tensor,
                    precision: torch.Tensor, iterations: int = 5000, batch_size: int | None = 128,
                    lr: float = 1e-3, generator: torch.Generator | None = None,
                    optimizer: torch.optim.Optimizer | None = None,
                    weight_decay: float = 0.0, worker=None,
                    trainer: "SupervisedTrainer | None" = None) -> torch.Tensor:
    """Minimize the eq. 13 mean term by Adam (minibatches drawn with `generator`).

    x [S, dX], mu_target [S, dU], precision [S, dU, dU] (SPD). batch_size None: full batch.
    Sets the input standardization from x on first use. Pass `optimizer` to keep Adam's state
    across iterations of the algorithm (else a fresh Adam). Returns losses [iterations]
    (minibatch loss before each update; on the inputs' device, no host sync inside the loop).
    worker: a `dgps.policy.worker.SupervisedWorker` to run the Adam loop in (CPU, fused Adam
    from `make_optimizer`; the same numbers, without sharing this process's GIL).
    trainer: the Adam loop (`SupervisedTrainer`); None: `PackedAdamTrainer` (the plain loop
    where the packed one does not apply).
    """
    S = x.shape[0]
    if x.dim() != 2 or x.shape[1] != policy.dX:
        raise ValueError(f"x: expected shape [S, dX] = [S, {policy.dX}], got {list(x.shape)}")
    if tuple(mu_target.shape) != (S, policy.dU):
        raise ValueError(f"mu_target: expected shape [S, dU] = [{S}, {policy.dU}], got "
                         f"{list(mu_target.shape)}")
    if tuple(precision.shape) != (S, policy.dU, policy.dU):
        raise ValueError(f"precision: expected shape [S, dU, dU] = [{S}, {policy.dU}, {policy.dU}], "
                         f"got {list(precision.shape)}")
    if S < 1 or iterations < 0:
        raise ValueError(f"x, iterations: need S >= 1 and iterations >= 0, got {S}, {iterations}")
    opt = optimizer or make_optimizer(policy, lr=lr, weight_decay=weight_decay)
    xs, mus, P, idx_all = _step_inputs(policy, x, mu_target, precision, iterations, batch_size, generator)
    B = S if idx_all is None else idx_all.shape[1]
    linears = _linear_layers(policy)
    chunk = max(1, min(iterations, 2**22 // max(1, B * (policy.dX + 1 + policy.dU * (1 + policy.dU)))))
    policy.train()
    losses = (trainer or PackedAdamTrainer())(linears, opt, xs, mus, P, idx_all, iterations, chunk, worker)
    policy.eval()
    return losses


def _step_inputs(policy: GlobalPolicy, x, mu_target, precision, iterations: int, batch_size: int | None,
                 generator: torch.Generator | None):
    """What the Adam loop of `supervised_step` takes, on the policy's device and dtype: the
    standardized inputs xs [S, dX] (the standardization set from x on first use), targets
    [S, dU], symmetrized precisions [S, dU, dU] and the minibatch rows idx_all [iterations, B]
    drawn from `generator` (None for a full batch: batch_size None or >= S)."""
    S = x.shape[0]
    policy.set_standardization(x)
    dt, dev = policy.param_dtype, policy.x_mean.device
    P = precision.to(dev, torch.float64)
    P = (0.5 * (P + P.mT)).to(dt)
    with torch.no_grad():  # the standardization is fixed during the step: apply it once
        xs = ((x.to(dev, dt) - policy.x_mean) / policy.x_std).contiguous()
    idx_all = None
    if not (batch_size is None or batch_size >= S):
        gdev = generator.device if generator is not None else torch.device("cpu")
        idx_all = torch.randint(S, (iterations, int(batch_size)), generator=generator, device=gdev).to(dev)
    return xs, mu_target.to(dev, dt), P, idx_all


class SupervisedTrainer(Protocol):
    """The supervised step's Adam loop: `iterations` minibatch steps of the eq. 13 mean term on
    the policy's Linear layers `linears`, minibatch j = rows idx_all[j] (None: all) of the
    standardized inputs xs [S, dX], targets mus [S, dU] and precisions P [S, dU, dU], processed
    `chunk` steps at a time; `opt`'s parameters and state are left as `opt.step()` leaves them.
    Returns the losses [iterations] (each minibatch's, before its update). `worker`: a
    `SupervisedWorker` the loop may run in (used only where `uses_worker`)."""

    name: str
    uses_worker: bool

    def __call__(self, linears, opt, xs, mus, P, idx_all, iterations: int, chunk: int,
                 worker=None) -> torch.Tensor: ...


class PlainAdamTrainer:
    """The reference: the hand-written eq. 13 gradient into .grad, then `opt.step()` (any
    optimizer), one minibatch at a time (`_train_plain`)."""

    name, uses_worker = "plain", False

    def __call__(self, linears, opt, xs, mus, P, idx_all, iterations, chunk, worker=None):
        return _train_plain(linears, opt, xs, mus, P, idx_all, iterations, chunk)


class PackedAdamTrainer:
    """The parameters and Adam's moments packed in one flat vector (`dgps.policy.packed_adam`, in
    `worker`'s process if given): the same numbers as the plain loop with torch's fused Adam
    (tests/test_policy.py). Any other optimizer runs the plain loop."""

    name, uses_worker = "packed", True

    def __call__(self, linears, opt, xs, mus, P, idx_all, iterations, chunk, worker=None):
        if _packed_adam_applies(opt, linears):
            return _train_packed(linears, opt, xs, mus, P, idx_all, iterations, chunk, worker)
        return _train_plain(linears, opt, xs, mus, P, idx_all, iterations, chunk)


class GraphedAdamTrainer:
    """The packed loop on CUDA with each chunk of steps replayed from one captured CUDA graph
    (`dgps.policy.packed_adam.graphed_adam_loop`): the same kernels in the same order, so the
    packed loop's numbers, without a kernel launch from Python per op. CUDA only (the config
    refuses it elsewhere); any other optimizer runs the plain loop."""

    name, uses_worker = "graphed", False

    def __call__(self, linears, opt, xs, mus, P, idx_all, iterations, chunk, worker=None):
        if xs.device.type != "cuda":
            raise ValueError(f"accel.supervised: 'graphed' replays CUDA graphs, got tensors on {xs.device}")
        if _packed_adam_applies(opt, linears):
            return _train_packed(linears, opt, xs, mus, P, idx_all, iterations, chunk, loop=graphed_adam_loop)
        return _train_plain(linears, opt, xs, mus, P, idx_all, iterations, chunk)


TRAINERS = {"plain": PlainAdamTrainer, "packed": PackedAdamTrainer, "graphed": GraphedAdamTrainer}


def supervised_trainer(name: str) -> SupervisedTrainer:
    """The trainer of `accel.supervised`: "plain" (the reference) or "packed"."""
    if name not in TRAINERS:
        raise ValueError(f"supervised: expected one of {', '.join(TRAINERS)}, got {name!r}")
    return TRAINERS[name]()


def _train_plain(linears, opt, xs, mus, P, idx_all, iterations, chunk) -> torch.Tensor:
    """Any optimizer: the hand-written gradient into .grad, then `opt.step()` per minibatch."""
    params = [p for lin in linears for p in (lin.weight, lin.bias)]
    for p in params:
        p.grad = torch.zeros_like(p)
    losses = torch.empty(iterations, dtype=xs.dtype, device=xs.device)
    with torch.no_grad():
        for start in range(0, iterations, chunk):
            stop = min(iterations, start + chunk)
            Xc, Mc, Pc = _minibatches(xs, mus, P, idx_all, start, stop)
            for j in range(stop - start):
                losses[start + j] = _eq13_step_grads(linears, Xc[j], Mc[j], Pc[j])
                opt.step()
    for p in params:
        p.grad = None
    return losses


def make_optimizer(policy: nn.Module, lr: float = 1e-3, weight_decay: float = 0.0
                   ) -> torch.optim.Optimizer:
    """Adam for the supervised step: the fused implementation (one kernel per step for all
    parameters, CPU and CUDA) instead of several ops per parameter tensor. weight_decay
    (`task.policy.weight_decay`): torch Adam's coupled L2, gradient + weight_decay * w on every
    parameter, i.e. weight_decay * sum w^2 / 2 added to the eq. 13 mean loss (not AdamW's decay)."""
    return torch.optim.Adam(policy.parameters(), lr=lr, weight_decay=weight_decay, fused=True)


def _packed_adam_applies(opt: torch.optim.Optimizer, linears: list[nn.Linear]) -> bool:
    """Whether `_train_packed` reproduces `opt.step()`: a fused torch Adam (what `make_optimizer`
    builds) of one parameter group holding exactly the layers' parameters, plain Adam options."""
    if not isinstance(opt, torch.optim.Adam) or len(opt.param_groups) != 1:
        return False
    g = opt.param_groups[0]
    params = [p for lin in linears for p in (lin.weight, lin.bias)]
    return (bool(g.get("fused")) and not g["amsgrad"] and not g["maximize"] and not g["capturable"]
            and not g["differentiable"] and not g.get("decoupled_weight_decay", False)
            and not torch.is_tensor(g["lr"]) and len(g["params"]) == len(params)
            and {id(p) for p in g["params"]} == {id(p) for p in params}
            and all(p.requires_grad for p in params))


@torch.no_grad()
def _train_packed(linears, opt, xs, mus, P, idx_all, iterations, chunk, worker=None,
                  loop=packed_adam_loop) -> torch.Tensor:
    """The supervised loop on the parameters and Adam's moments packed into one flat vector
    (`loop`: `dgps.policy.packed_adam.packed_adam_loop`, or `graphed_adam_loop` on CUDA; in
    `worker`'s process if given). At the end the parameters and the optimizer state are written
    back as `opt.step()` would have left them (same elementwise Adam; tests/test_policy.py compares
    with the plain loop).
    """
    dt, dev = xs.dtype, xs.device
    if iterations == 0:
        return torch.empty(0, dtype=dt, device=dev)
    theta, exp_avg, exp_avg_sq, step, shapes, hyper = _pack_adam(linears, opt, dt, dev)
    args = (theta, exp_avg, exp_avg_sq, step, shapes, xs, mus, P, idx_all, iterations, chunk, hyper)
    losses = None
    if worker is not None and dev.type == "cpu":
        try:
            theta, exp_avg, exp_avg_sq, losses = worker.run(*args)
        except WorkerExited as e:  # the same loop here: same numbers, only slower beside the pipeline
            warnings.warn(f"{e}; running the supervised step in this process")
    if losses is None:
        losses = loop(*args)
    _unpack_adam(linears, opt, theta, exp_avg, exp_avg_sq, step + iterations, shapes)
    return losses


def _pack_adam(linears, opt, dt, dev):
    """The layers' parameters and `opt`'s Adam moments packed (`dgps.policy.packed_adam`): theta,
    exp_avg, exp_avg_sq [sum_l out_l (in_l + 1)], the step count (0-d), the layer shapes and
    Adam's hyperparameters."""
    g = opt.param_groups[0]
    shapes = [(lin.out_features, lin.in_features) for lin in linears]

    def pack(w_of, b_of):
        flat = torch.empty(sum(o * (i + 1) for o, i in shapes), dtype=dt, device=dev)
        for v, lin in zip(layer_blocks(flat, shapes), linears):
            v[:, :-1].copy_(w_of(lin))
            v[:, -1].copy_(b_of(lin))
        return flat

    fresh = any(not opt.state.get(p) for lin in linears for p in (lin.weight, lin.bias))
    theta = pack(lambda l: l.weight, lambda l: l.bias)
    if fresh:  # as Adam's first step would create it
        exp_avg, exp_avg_sq = torch.zeros_like(theta), torch.zeros_like(theta)
        step = torch.zeros((), dtype=torch.float32, device=dev)
    else:
        exp_avg = pack(lambda l: opt.state[l.weight]["exp_avg"], lambda l: opt.state[l.bias]["exp_avg"])
        exp_avg_sq = pack(lambda l: opt.state[l.weight]["exp_avg_sq"],
                          lambda l: opt.state[l.bias]["exp_avg_sq"])
        step = opt.state[linears[0].weight]["step"].detach().clone()
    return theta, exp_avg, exp_avg_sq, step, shapes, {k: g[k] for k in ("lr", "betas", "eps", "weight_decay")}


@torch.no_grad()
def _unpack_adam(linears, opt, theta, exp_avg, exp_avg_sq, step, shapes) -> None:
    """The inverse of `_pack_adam`: the parameters and `opt`'s state as `opt.step()` leaves them."""
    for v, m1, m2, lin in zip(*(layer_blocks(t, shapes) for t in (theta, exp_avg, exp_avg_sq)), linears):
        for p, sl in ((lin.weight, (slice(None), slice(None, -1))), (lin.bias, (slice(None), -1))):
            p.copy_(v[sl])
            opt.state[p] = {"step": step.clone(), "exp_avg": m1[sl].contiguous(),
                            "exp_avg_sq": m2[sl].contiguous()}


@torch.no_grad()
def supervised_steps(policies: Sequence[GlobalPolicy], xs, mus, precisions, iterations: int, batch_size: int,
                     generators: Sequence[torch.Generator], optimizers: Sequence[torch.optim.Optimizer],
                     worker=None, graphed: bool = False) -> list[torch.Tensor]:
    """`supervised_step` of R networks of one shape at once (R runs of a lockstep batch, each its
    own data xs[r] [S_r, dX], mus[r] [S_r, dU], precisions[r] [S_r, dU, dU], generator and Adam
    `make_optimizer` built): one `dgps.policy.packed_adam.stacked_adam_loop`. Each run's minibatches
    are the ones its generator draws alone, so its numbers are supervised_step's to float32
    rounding. Where the stacked loop does not apply (full batches, another optimizer), each run's
    `supervised_step` runs in turn. worker: a `dgps.policy.worker.SupervisedWorker` to run the
    stacked loop in (CPU; the same numbers). graphed (CUDA, `accel.supervised=graphed`): the stacked
    loop's chunks replayed from one captured CUDA graph (the same numbers). Returns each run's
    losses [iterations]."""
    linears = [_linear_layers(p) for p in policies]
    stackable = (iterations > 0 and len({(p.dX, p.dU, p.hidden, p.param_dtype) for p in policies}) == 1
                 and all(batch_size is not None and batch_size < x.shape[0] for x in xs)
                 and all(_packed_adam_applies(o, lin) for o, lin in zip(optimizers, linears))
                 and len({tuple(o.param_groups[0][k] for k in ("lr", "betas", "eps", "weight_decay"))
                          for o in optimizers}) == 1)
    if not stackable:
        trainer = GraphedAdamTrainer() if graphed else None
        return [supervised_step(p, x, m, P, iterations=iterations, batch_size=batch_size, generator=g, optimizer=o,
                                worker=worker, trainer=trainer)
                for p, x, m, P, g, o in zip(policies, xs, mus, precisions, generators, optimizers)]
    dt, dev = policies[0].param_dtype, policies[0].x_mean.device
    data, packed = [], []
    for p, x, m, P, g, o, lin in zip(policies, xs, mus, precisions, generators, optimizers, linears):
        data.append(_step_inputs(p, x, m, P, iterations, batch_size, g))
        packed.append(_pack_adam(lin, o, dt, dev))
    theta, m1, m2 = (torch.stack([pk[i] for pk in packed]) for i in range(3))
    step = torch.stack([pk[3] for pk in packed])
    shapes, hyper = packed[0][4], packed[0][5]
    B = int(batch_size)
    chunk = max(1, min(iterations, 2**22 // max(1, len(policies) * B * (policies[0].dX + 1 + policies[0].dU
                                                                          * (1 + policies[0].dU)))))
    args = (theta, m1, m2, step, shapes, *(list(c) for c in zip(*data)), iterations, chunk, hyper)
    losses = None
    if worker is not None and dev.type == "cpu":
        try:
            theta, m1, m2, losses = worker.run_stacked(*args)
        except WorkerExited as e:  # the same loop here: same numbers
            warnings.warn(f"{e}; running the supervised step in this process")
    if losses is None:
        if graphed and dev.type != "cuda":
            raise ValueError(f"accel.supervised: 'graphed' replays CUDA graphs, got tensors on {dev}")
        losses = stacked_adam_loop(*args, capture=cuda_graph if graphed else None)
    for r, (lin, o) in enumerate(zip(linears, optimizers)):
        _unpack_adam(lin, o, theta[r], m1[r], m2[r], step[r] + iterations, shapes)
    return list(losses.unbind(0))


def _linear_layers(policy: GlobalPolicy) -> list[nn.Linear]:
    """The Linear layers of the policy's Linear-ReLU-...-Linear stack (checked)."""
    mods = list(policy.net)
    lins = mods[0::2]
    if not (all(isinstance(m, nn.Linear) for m in lins)
            and all(isinstance(m, nn.ReLU) for m in mods[1::2]) and len(mods) % 2 == 1):
        raise ValueError("policy.net: the supervised step expects Linear, ReLU, ..., Linear layers")
    return lins


def _eq13_step_grads(linears: list[nn.Linear], x: torch.Tensor, mu: torch.Tensor,
                     P: torch.Tensor) -> torch.Tensor:
    """Minibatch eq. 13 mean term mean_s d_s' P_s d_s (d = mu_theta - mu) and its gradient,
    written into the layers' .grad: the MLP's backward pass by hand (a dozen ops per step instead
    of autograd's graph; tests/test_policy.py checks it against autograd).

    x [B, dX] standardized inputs, mu [B, dU], P [B, dU, dU] symmetric. Returns the loss (0-d).
    """
    B = x.shape[0]
    acts = [x]
    h = x
    for lin in linears[:-1]:
        h = torch.addmm(lin.bias, h, lin.weight.t()).relu_()
        acts.append(h)
    d = torch.addmm(linears[-1].bias, h, linears[-1].weight.t()) - mu
    Pd = torch.bmm(P, d.unsqueeze(-1)).squeeze(-1)
    loss = (Pd * d).sum() / B
    g = Pd.mul_(2.0 / B)  # d loss / d output
    for j in range(len(linears) - 1, -1, -1):
        lin = linears[j]
        torch.mm(g.t(), acts[j], out=lin.weight.grad)
        torch.sum(g, 0, out=lin.bias.grad)
        if j:
            g = (g @ lin.weight).mul_(acts[j] > 0)
    return loss


def closed_form_covariance(precision: torch.Tensor, diagonal: bool = False, min_var: float = 0.0
                           ) -> torch.Tensor:
    """Sigma_theta minimizing the eq. 13 covariance term over S sample states.

    precision [S, dU, dU] -> [dU, dU] float64: (mean_s P_s)^-1, or with `diagonal`
    diag(1 / diag(mean_s P_s)) (the minimizer among diagonal covariances). `min_var` > 0: the
    minimizer subject to a floor, diagonal: every variance >= min_var (each clipped from below);
    full: Sigma >= min_var I (the eigenvalues clipped, the eigenvectors kept; the problem is convex
    and the minimizer commutes with mean_s P_s).
    """
    if not (min_var >= 0 and math.isfinite(min_var)):
        raise ValueError(f"min_var: must be finite and >= 0, got {min_var}")
    if precision.dim() != 3 or precision.shape[1] != precision.shape[2] or precision.shape[0] < 1:
        raise ValueError(f"precision: expected shape [S, dU, dU] with S >= 1, got {list(precision.shape)}")
    pbar = precision.to(torch.float64).mean(0)
    pbar = 0.5 * (pbar + pbar.mT)
    if diagonal:
        return torch.diag((1.0 / pbar.diagonal()).clamp_min(min_var))
    cov = torch.cholesky_inverse(torch.linalg.cholesky(pbar))
    cov = 0.5 * (cov + cov.mT)
    if min_var > 0:
        w, v = torch.linalg.eigh(cov)
        cov = (v * w.clamp_min(min_var)[..., None, :]) @ v.mT
        cov = 0.5 * (cov + cov.mT)
    return cov


def clip_precision(precision: torch.Tensor, factor: float) -> torch.Tensor:
    """Each sample's precision scaled down so that its trace is at most `factor` times the median
    trace over the samples (factor 0: unchanged). precision [S, dU, dU] -> [S, dU, dU].

    A sample's precision is its weight in the eq. 13 loss; near a target the local covariances
    shrink by orders of magnitude (the Lorentzian's curvature 2 w / gamma), and the few steps
    there would outweigh all others. The cap keeps each precision's shape (direction
    weighting), only its scale, as the robust median cap on the sample weights of the original
    GPS code keeps every weight within twice the median."""
    if factor < 0 or (0 < factor < 1):
        raise ValueError(f"factor: must be 0 (none) or >= 1, got {factor}")
    if factor == 0 or precision.shape[0] == 0:
        return precision
    tr = precision.diagonal(dim1=-2, dim2=-1).sum(-1)
    cap = factor * tr.median()
    scale = torch.where(tr > cap, cap / tr, torch.ones_like(tr))
    return precision * scale[:, None, None]


def supervised_targets(samples: SampleBatch, local: LinearGaussianPolicy, drop_worst_k: int = 0,
                       action_limit: torch.Tensor | None = None
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Training set of eq. 13 from the samples and the local controllers p_i.

    samples [M, N, T, ...], local K [M, T, dU, dX], k [M, T, dU], cov [M, T, dU, dU].
    Uses every usable sample state; `drop_worst_k` drops the k highest-total-cost usable samples
    of each condition (the "MDGPS no k/N worst" baseline). `action_limit` [dU]: targets clipped
    to +-limit, the torque the simulator would apply (a mean beyond it is not a target the
    network can be asked to reach: every command beyond acts the same).
    Returns x [S, dX], mu_target [S, dU] = K_t x + k_t, precision [S, dU, dU] = C_t^-1, float64,
    ordered by (m, n, t) over the kept samples.
    """
    M, N, T, dX = samples.x.shape
    if (local.M, local.T, local.dX, local.dU) != (M, T, dX, samples.dU):
        raise ValueError(f"local: expected (M, T, dX, dU) = {(M, T, dX, samples.dU)}, got "
                         f"{(local.M, local.T, local.dX, local.dU)}")
    keep = samples.usable()
    if drop_worst_k:
        keep = keep & drop_worst_mask(samples.total_cost(), drop_worst_k, keep)
    dev = samples.device
    x = samples.x.to(torch.float64)
    K, k, prec = (t.to(dev, torch.float64) for t in (local.K, local.k, local.inv_cov))
    mu = torch.einsum("mtij,mntj->mnti", K, x) + k[:, None]
    if action_limit is not None:
        lim = torch.as_tensor(action_limit, dtype=torch.float64, device=dev)
        mu = torch.clamp(mu, -lim, lim)
    prec = prec[:, None].expand(M, N, T, samples.dU, samples.dU)
    sel = keep[:, :, None].expand(M, N, T)
    return x[sel], mu[sel], prec[sel]
