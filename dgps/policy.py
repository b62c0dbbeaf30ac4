"""Global policy pi_theta: MLP, input standardization, supervised step (paper eq. 13), covariance.

The network runs in float32 by default (the supervised step is the loop's biggest cost); the
linearization (dgps.linearize_policy) evaluates it and converts outputs to float64.
The eq. 13 objective, KL(pi_theta || p) summed over sample states, splits into a mean term
(mu_theta(x) - mu_p(x))' C_p^-1 (mu_theta(x) - mu_p(x)) minimized by Adam over theta and a
covariance term minimized in closed form by Sigma_theta = (mean of C_p^-1)^-1 (full) or, for a
diagonal Sigma_theta, 1 / diag(mean of C_p^-1).
"""
from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from dgps.good_bad import drop_worst_mask
from dgps.lqg import LinearGaussianPolicy
from dgps.samples import SampleBatch

__all__ = ["GlobalPolicy", "eq13_loss", "supervised_step", "closed_form_covariance",
           "supervised_targets", "make_optimizer"]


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
                    weight_decay: float = 0.0) -> torch.Tensor:
    """Minimize the eq. 13 mean term by Adam (minibatches drawn with `generator`).

    x [S, dX], mu_target [S, dU], precision [S, dU, dU] (SPD). batch_size None: full batch.
    Sets the input standardization from x on first use. Pass `optimizer` to keep Adam's state
    across iterations of the algorithm (else a fresh Adam). Returns losses [iterations]
    (minibatch loss before each update; on the inputs' device, no host sync inside the loop).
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
    policy.set_standardization(x)
    dt, dev = policy.param_dtype, policy.x_mean.device
    P = precision.to(dev, torch.float64)
    P = (0.5 * (P + P.mT)).to(dt)
    with torch.no_grad():  # the standardization is fixed during the step: apply it once
        xs = ((x.to(dev, dt) - policy.x_mean) / policy.x_std).contiguous()
    mus = mu_target.to(dev, dt)
    opt = optimizer or make_optimizer(policy, lr=lr, weight_decay=weight_decay)
    full = batch_size is None or batch_size >= S
    B = S if full else int(batch_size)
    if not full:
        gdev = generator.device if generator is not None else torch.device("cpu")
        idx_all = torch.randint(S, (iterations, B), generator=generator, device=gdev).to(dev)
    linears = _linear_layers(policy)
    params = [p for lin in linears for p in (lin.weight, lin.bias)]
    for p in params:
        p.grad = torch.zeros_like(p)
    losses = torch.empty(iterations, dtype=dt, device=dev)
    step = _adam_stepper(opt)
    chunk = max(1, min(iterations, 2**22 // max(1, B * (policy.dX + policy.dU * (1 + policy.dU)))))
    policy.train()
    with torch.no_grad():
        for start in range(0, iterations, chunk):
            stop = min(iterations, start + chunk)
            if not full:  # gather a chunk of minibatches at once (one index op, not 3 per step)
                i = idx_all[start:stop]
                Xc, Mc, Pc = xs[i], mus[i], P[i]
            for it in range(start, stop):
                if full:
                    xb, mb, pb = xs, mus, P
                else:
                    xb, mb, pb = Xc[it - start], Mc[it - start], Pc[it - start]
                losses[it] = _eq13_step_grads(linears, xb, mb, pb)
                step()
    policy.eval()
    for p in params:
        p.grad = None
    return losses


def make_optimizer(policy: nn.Module, lr: float = 1e-3, weight_decay: float = 0.0
                   ) -> torch.optim.Optimizer:
    """Adam for the supervised step: the fused implementation (one kernel per step for all
    parameters, CPU and CUDA) instead of several ops per parameter tensor."""
    return torch.optim.Adam(policy.parameters(), lr=lr, weight_decay=weight_decay, fused=True)


def _adam_stepper(opt: torch.optim.Optimizer):
    """A callable doing `opt.step()`. For a fused torch Adam of one parameter group (what
    `make_optimizer` builds) it calls the fused kernel directly once the state exists, as
    `Adam.step` does (step counters + 1, then `torch._fused_adam_`), without the ~0.1 ms of Python
    per call that 5000 steps per iteration pay; bitwise equal to `opt.step()` (tested). Any other
    optimizer: its own `step`."""
    g = opt.param_groups[0] if len(opt.param_groups) == 1 else None
    plain = (not isinstance(opt, torch.optim.Adam) or g is None or not g.get("fused")
             or g["amsgrad"] or g["maximize"] or g["capturable"] or g["differentiable"]
             or g.get("decoupled_weight_decay", False) or torch.is_tensor(g["lr"]))
    if plain:
        return opt.step
    params = [p for p in g["params"] if p.requires_grad]
    cache: dict = {}

    def step():
        if not cache:
            opt.step()  # creates the state exactly as torch does
            st = [opt.state[p] for p in params]
            if any(s.get("step") is None for s in st):
                cache["plain"] = True
                return
            cache["args"] = ([s["exp_avg"] for s in st], [s["exp_avg_sq"] for s in st],
                             [s["step"] for s in st])
            return
        if cache.get("plain"):
            opt.step()
            return
        exp_avg, exp_avg_sq, steps = cache["args"]
        b1, b2 = g["betas"]
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(params, [p.grad for p in params], exp_avg, exp_avg_sq, [], steps,
                           amsgrad=False, lr=g["lr"], beta1=b1, beta2=b2,
                           weight_decay=g["weight_decay"], eps=g["eps"], maximize=False,
                           grad_scale=None, found_inf=None)

    return step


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


def closed_form_covariance(precision: torch.Tensor, diagonal: bool = False) -> torch.Tensor:
    """Sigma_theta minimizing the eq. 13 covariance term over S sample states.

    precision [S, dU, dU] -> [dU, dU] float64: (mean_s P_s)^-1, or with `diagonal`
    diag(1 / diag(mean_s P_s)) (the minimizer among diagonal covariances).
    """
    if precision.dim() != 3 or precision.shape[1] != precision.shape[2] or precision.shape[0] < 1:
        raise ValueError(f"precision: expected shape [S, dU, dU] with S >= 1, got {list(precision.shape)}")
    pbar = precision.to(torch.float64).mean(0)
    pbar = 0.5 * (pbar + pbar.mT)
    if diagonal:
        return torch.diag(1.0 / pbar.diagonal())
    cov = torch.cholesky_inverse(torch.linalg.cholesky(pbar))
    return 0.5 * (cov + cov.mT)


def supervised_targets(samples: SampleBatch, local: LinearGaussianPolicy, drop_worst_k: int = 0
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Training set of eq. 13 from the samples and the local controllers p_i.

    samples [M, N, T, ...], local K [M, T, dU, dX], k [M, T, dU], cov [M, T, dU, dU].
    Uses every usable sample state; `drop_worst_k` drops the k highest-total-cost usable samples
    of each condition (the "MDGPS no k/N worst" baseline).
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
    prec = prec[:, None].expand(M, N, T, samples.dU, samples.dU)
    sel = keep[:, :, None].expand(M, N, T)
    return x[sel], mu[sel], prec[sel]
