"""The supervised step's inner loop on packed parameters (torch only, so a worker process that
imports just this module starts in the time it takes to import torch).

Layer l of an L-layer Linear-ReLU-...-Linear MLP is the contiguous [out, in + 1] block [W | b] of
one flat parameter vector, and every activation buffer carries a trailing ones column, so the bias
rides in the matrix products (forward and gradient) and one fused-Adam call per step updates every
parameter (docs/performance.md, change 9). `dgps.policy.network` packs a network and its Adam state into this
form and back; `dgps.policy.worker` runs the same function in a child process.
"""
from __future__ import annotations

import warnings
from typing import List

import torch

__all__ = ["packed_adam_loop", "graphed_adam_loop", "cuda_graph", "stacked_adam_loop", "minibatches", "layer_blocks"]


def layer_blocks(flat: torch.Tensor, shapes: list[tuple[int, int]]) -> list[torch.Tensor]:
    """Views [out_l, in_l + 1] = [W_l | b_l] of a packed vector [sum_l out_l (in_l + 1)]."""
    return [v.view(o, i + 1) for v, (o, i) in zip(flat.split([o * (i + 1) for o, i in shapes]), shapes)]


def minibatches(xs, mus, P, idx_all, start, stop):
    """Minibatches start..stop-1 as lists of [B, .] views (one gather per chunk, not 3 per step)."""
    if idx_all is None:  # full batch
        n = stop - start
        return [xs] * n, [mus] * n, [P] * n
    i = idx_all[start:stop]
    return xs[i].unbind(0), mus[i].unbind(0), P[i].unbind(0)


def packed_adam_loop(theta: torch.Tensor, exp_avg: torch.Tensor, exp_avg_sq: torch.Tensor,
                     step: torch.Tensor, shapes: list[tuple[int, int]], xs: torch.Tensor,
                     mus: torch.Tensor, P: torch.Tensor, idx_all: torch.Tensor | None,
                     iterations: int, chunk: int, hyper: dict, scripted: bool = False) -> torch.Tensor:
    """`iterations` Adam steps on the eq. 13 mean term, in place on theta and the moments.

    theta, exp_avg, exp_avg_sq [sum_l out_l (in_l + 1)]: packed parameters and Adam moments;
    step: Adam's step count before the loop (0-d float32); shapes [(out_l, in_l)];
    xs [S, dX] standardized inputs, mus [S, dU] targets, P [S, dU, dU] symmetric precisions;
    idx_all [iterations, B] minibatch rows (None: full batch); chunk: minibatches gathered at once;
    hyper: lr, betas, eps, weight_decay (Adam's coupled L2: the gradient + weight_decay * theta, as
    torch.optim.Adam's). Returns losses [iterations] (minibatch loss before each
    update). All buffers are preallocated and written with `out=`: a step is 5 L ops.
    scripted: run each chunk's steps compiled by TorchScript (`_scripted()`, the same ops without the
    Python interpreter between them; it holds the GIL throughout, so only for a process of its own).
    """
    loop = _Loop(theta, exp_avg, exp_avg_sq, step, shapes, xs, mus, P, idx_all, iterations, hyper,
                 _scripted() if scripted else _steps)
    # the loop's buffers and views were made by _Loop, outside: inside, only in-place writes to
    # them (allowed on normal tensors) and temporaries; no version counters or autograd dispatch
    with torch.inference_mode():
        _run_chunks(iterations, chunk, loop.run)
    return loop.losses.mul_(0.5)


class _Loop:
    """The preallocated buffers and views of one packed Adam loop (`packed_adam_loop`), and
    `run(start, stop)`: its steps start..stop-1. `run_static` runs `chunk` steps whose minibatch
    rows and step counts are read from the static buffers idx_buf / step_buf and whose losses go
    to loss_buf (what a captured CUDA graph replays, `graphed_adam_loop`)."""

    def __init__(self, theta, exp_avg, exp_avg_sq, step, shapes, xs, mus, P, idx_all, iterations, hyper, steps):
        dt, dev = xs.dtype, xs.device
        self.idx_all, self.hyper, self.steps = idx_all, hyper, steps
        self.theta, self.exp_avg, self.exp_avg_sq = theta, exp_avg, exp_avg_sq
        # Adam's step counter for every step of the loop, precomputed (no increment op per step)
        self.step_all = step + torch.arange(1, iterations + 1, dtype=step.dtype, device=dev)
        self.step_at = self.step_all.unbind(0)
        self.grad = torch.zeros_like(theta)
        W, self.dW = layer_blocks(theta, shapes), layer_blocks(self.grad, shapes)
        self.W_t = [w.t() for w in W]                  # [in + 1, out]: forward products
        self.W_no_bias = [w[:, :-1] for w in W]        # [out, in]: backward products
        B = self.B = xs.shape[0] if idx_all is None else idx_all.shape[1]
        ones = torch.ones(xs.shape[0], 1, dtype=dt, device=dev)
        self.xs1 = torch.cat([xs, ones], 1)            # inputs with the ones column
        # layer l's activation buffers carry the ones column; layer 0's input is the minibatch itself
        self.acts = [torch.ones(B, i + 1, dtype=dt, device=dev) for _, i in shapes[1:]]
        self.hidden = [a[:, :-1] for a in self.acts]
        self.pre = [torch.empty(B, o, dtype=dt, device=dev) for o, _ in shapes[:-1]]
        self.back = [torch.empty(B, i, dtype=dt, device=dev) for _, i in shapes[1:]]
        self.back_t = [b.t() for b in self.back]
        self.d = torch.empty(B, shapes[-1][0], dtype=dt, device=dev)
        self.Pd = torch.empty(B, shapes[-1][0], dtype=dt, device=dev)
        # the output gradient is (2 / B) P d: scale P once, subtract mu inside the last product
        self.P2, self.neg_mus = P * (2.0 / B), -mus
        self.losses = torch.empty(iterations, dtype=dt, device=dev)
        self.loss_at = self.losses.unbind(0)

    def _call(self, Xc, Mc, Pc, steps, losses) -> None:
        h = self.hyper
        b1, b2 = h["betas"]
        self.steps(list(Xc), list(Mc), list(Pc), self.W_t, self.W_no_bias, self.dW, self.acts, self.hidden,
                   self.pre, self.back, self.back_t, self.d, self.Pd, [self.theta], [self.grad],
                   [self.exp_avg], [self.exp_avg_sq], list(steps), list(losses), h["lr"], b1, b2,
                   h["weight_decay"], h["eps"])

    def run(self, start: int, stop: int) -> None:
        Xc, Mc, Pc = minibatches(self.xs1, self.neg_mus, self.P2, self.idx_all, start, stop)
        self._call(Xc, Mc, Pc, self.step_at[start:stop], self.loss_at[start:stop])

    def static_buffers(self, chunk: int) -> None:
        dev = self.xs1.device
        self.idx_buf = None if self.idx_all is None else torch.empty(chunk, self.B, dtype=self.idx_all.dtype, device=dev)
        self.step_buf = torch.empty(chunk, dtype=self.step_all.dtype, device=dev)
        self.loss_buf = torch.empty(chunk, dtype=self.losses.dtype, device=dev)

    def run_static(self) -> None:
        n = self.step_buf.shape[0]
        if self.idx_buf is None:
            Xc, Mc, Pc = [self.xs1] * n, [self.neg_mus] * n, [self.P2] * n
        else:
            Xc, Mc, Pc = (t[self.idx_buf].unbind(0) for t in (self.xs1, self.neg_mus, self.P2))
        self._call(Xc, Mc, Pc, self.step_buf.unbind(0), self.loss_buf.unbind(0))

    def load_static(self, start: int, stop: int) -> None:
        if self.idx_buf is not None:
            self.idx_buf.copy_(self.idx_all[start:stop])
        self.step_buf.copy_(self.step_all[start:stop])


def cuda_graph(body):
    """`body` captured as a CUDA graph; the returned function replays it (torch.cuda.CUDAGraph)."""
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        body()
    return g.replay


def graphed_adam_loop(theta: torch.Tensor, exp_avg: torch.Tensor, exp_avg_sq: torch.Tensor,
                      step: torch.Tensor, shapes: list[tuple[int, int]], xs: torch.Tensor,
                      mus: torch.Tensor, P: torch.Tensor, idx_all: torch.Tensor | None,
                      iterations: int, chunk: int, hyper: dict, capture=cuda_graph) -> torch.Tensor:
    """`packed_adam_loop` with each chunk of `chunk` steps replayed from one captured CUDA graph:
    the chunk's minibatch rows and step counts are copied into static buffers, one replay runs
    its gathers, 5 L products and fused-Adam calls per step, and its losses are copied out. The
    first chunk runs eagerly (it initializes the libraries the capture must not see initialize),
    then one chunk is captured; a last partial chunk runs eagerly. Every step runs the kernels of
    `packed_adam_loop` in its order on the same buffers, so on one device the numbers are its
    numbers (tests/test_policy_graphed.py). capture(body) -> replay: `cuda_graph` on CUDA; a test
    passes `lambda body: body` to run the same bookkeeping without a GPU."""
    loop = _Loop(theta, exp_avg, exp_avg_sq, step, shapes, xs, mus, P, idx_all, iterations, hyper, _steps)
    chunk = max(1, min(int(chunk), iterations))
    loop.static_buffers(chunk)
    with torch.inference_mode():
        _run_chunks(iterations, chunk, loop.run, capture, loop.load_static, loop.run_static,
                    lambda start, stop: loop.losses[start:stop].copy_(loop.loss_buf))
    return loop.losses.mul_(0.5)


def _run_chunks(iterations: int, chunk: int, run, capture=None, load=None, body=None, store=None) -> None:
    """The chunk loop of the Adam loops: run(start, stop) runs steps start..stop-1 eagerly. With
    `capture` (capture(body) -> replay), each full chunk instead loads its minibatch rows and step
    counts into the static buffers (load(start, stop)), runs body() on them (eagerly for the first
    chunk, so that libraries initialize outside the capture; then the replay of its one capture)
    and stores its losses (store(start, stop)); a last, shorter chunk runs eagerly."""
    replay = None
    for start in range(0, iterations, chunk):
        stop = min(iterations, start + chunk)
        if capture is None or stop - start < chunk:
            run(start, stop)
            continue
        load(start, stop)
        if start > 0 and replay is None:
            replay = _captured(capture, body)
        (body if start == 0 else replay)()
        store(start, stop)


def _captured(capture, body):
    """capture(body), or body itself (eager, with a warning) where the capture fails: a capture
    only records, so nothing has run and the loop goes on with the same numbers."""
    try:
        return capture(body)
    except Exception as e:  # noqa: BLE001 - a slower but equal fallback
        warnings.warn(f"the supervised loop could not be captured as a CUDA graph ({type(e).__name__}: "
                      f"{e}); running it eagerly")
        return body


_SCRIPTED: dict = {}


def _scripted(fn=None):
    """`fn` (default `_steps`; also `_stacked_steps`) compiled by TorchScript, once per process.
    torch 2.13 marks `torch.jit.script` deprecated (torch is pinned); where it fails, the same
    Python function runs eagerly."""
    fn = _steps if fn is None else fn
    if fn not in _SCRIPTED:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                _SCRIPTED[fn] = torch.jit.script(fn)
        except Exception as e:  # noqa: BLE001 - a slower but equal fallback
            warnings.warn(f"TorchScript could not compile {fn.__name__} of the supervised loop ({e}); "
                          "running it eagerly")
            _SCRIPTED[fn] = fn
    return _SCRIPTED[fn]


def _steps(Xs: List[torch.Tensor], Ms: List[torch.Tensor], Ps: List[torch.Tensor], W_t: List[torch.Tensor],
           W_no_bias: List[torch.Tensor], dW: List[torch.Tensor], acts: List[torch.Tensor],
           hidden: List[torch.Tensor], pre: List[torch.Tensor], back: List[torch.Tensor],
           back_t: List[torch.Tensor], d: torch.Tensor, Pd: torch.Tensor, theta: List[torch.Tensor],
           grad: List[torch.Tensor], exp_avg: List[torch.Tensor], exp_avg_sq: List[torch.Tensor],
           steps: List[torch.Tensor],
           losses: List[torch.Tensor], lr: float, beta1: float, beta2: float, weight_decay: float,
           eps: float) -> None:
    """len(Xs) Adam steps on preallocated buffers, 5 ops per layer: forward, loss, backward by
    hand, one fused Adam update (eager Python, or compiled by `_scripted`: the same ops).
    acts, hidden, back, back_t: the buffers of layers 1..L-1 (layer 0's input is Xs[j]);
    theta, grad and the moments: one-element lists."""
    L = len(W_t)
    d_col, Pd_col, d_flat, Pd_flat, Pd_t = d.unsqueeze(-1), Pd.unsqueeze(-1), d.view(-1), Pd.view(-1), Pd.t()
    for j in range(len(Xs)):
        a = Xs[j]
        for l in range(L - 1):
            torch.mm(a, W_t[l], out=pre[l])
            torch.clamp_min(pre[l], 0, out=hidden[l])
            a = acts[l]
        torch.addmm(Ms[j], a, W_t[L - 1], out=d)  # d = mu_theta(x) - mu
        torch.bmm(Ps[j], d_col, out=Pd_col)  # d loss / d output
        torch.dot(Pd_flat, d_flat, out=losses[j])  # (2 / B) sum_s d' P d
        gout, gout_t = Pd, Pd_t
        for k in range(L):
            l = L - 1 - k
            torch.mm(gout_t, Xs[j] if l == 0 else acts[l - 1], out=dW[l])
            if l > 0:
                torch.mm(gout, W_no_bias[l], out=back[l - 1])
                torch.ops.aten.threshold_backward(back[l - 1], hidden[l - 1], 0, grad_input=back[l - 1])
                gout, gout_t = back[l - 1], back_t[l - 1]
        # the parameter lists come from the caller: TorchScript drops this call as dead code when
        # they are built here (it does not see the mutation through a fresh list)
        torch._fused_adam_(theta, grad, exp_avg, exp_avg_sq, [], steps[j:j + 1], lr=lr, beta1=beta1,
                           beta2=beta2, weight_decay=weight_decay, eps=eps, amsgrad=False, maximize=False)


def stacked_adam_loop(theta: torch.Tensor, exp_avg: torch.Tensor, exp_avg_sq: torch.Tensor,
                      step: torch.Tensor, shapes: list[tuple[int, int]], xs: list[torch.Tensor],
                      mus: list[torch.Tensor], P: list[torch.Tensor], idx_all: list[torch.Tensor],
                      iterations: int, chunk: int, hyper: dict, capture=None, scripted: bool = False
                      ) -> torch.Tensor:
    """`packed_adam_loop` for R networks of one shape at once (R runs of a lockstep batch): each
    layer's product is one batched product over the runs, one fused-Adam call updates them all.

    theta, exp_avg, exp_avg_sq [R, sum_l out_l (in_l + 1)] (row r run r's packed parameters and
    moments, updated in place); step [R] Adam's step counts before the loop; xs[r] [S_r, dX],
    mus[r] [S_r, dU], P[r] [S_r, dU, dU]: run r's standardized inputs, targets and symmetric
    precisions; idx_all[r] [iterations, B]: its minibatch rows (one B for all runs). Returns the
    losses [R, iterations]. Run r's numbers are `packed_adam_loop`'s on its own data to float32
    rounding (batched products sum in another order; tests/test_lockstep.py).
    capture: None (eager), or capture(body) -> replay (`cuda_graph` on CUDA): every full chunk
    after the first replays one captured chunk from static buffers, as `graphed_adam_loop` does,
    with the eager loop's numbers (tests/test_policy_graphed.py). scripted: each chunk's steps
    compiled by TorchScript (`_scripted`, the same ops; for the worker process, as
    `packed_adam_loop`'s)."""
    R, dt, dev = theta.shape[0], theta.dtype, theta.device
    B = idx_all[0].shape[1]
    if any(i.shape != (iterations, B) for i in idx_all):
        raise ValueError(f"idx_all: expected [{iterations}, {B}] for every run, got {[list(i.shape) for i in idx_all]}")
    sizes = [o * (i + 1) for o, i in shapes]
    W = [v.view(R, o, i + 1) for v, (o, i) in zip(theta.split(sizes, 1), shapes)]
    grad = torch.zeros_like(theta)
    dW = [v.view(R, o, i + 1) for v, (o, i) in zip(grad.split(sizes, 1), shapes)]
    W_t = [w.transpose(1, 2) for w in W]
    W_no_bias = [w[:, :, :-1] for w in W]
    # every run's rows in one table, each run's minibatch indices offset to its rows
    xs1 = torch.cat([torch.cat([x, torch.ones(x.shape[0], 1, dtype=dt, device=dev)], 1) for x in xs])
    offsets = torch.tensor([0] + [x.shape[0] for x in xs[:-1]], device=dev).cumsum(0)
    idx = torch.stack([i.to(dev) + o for i, o in zip(idx_all, offsets)], 1)  # [iterations, R, B]
    neg_mus, P2 = -torch.cat(mus), torch.cat(P) * (2.0 / B)
    step_at = (step[:, None] + torch.arange(1, iterations + 1, dtype=step.dtype, device=dev)).t().contiguous()
    thetas, grads, m1s, m2s = theta.unbind(0), grad.unbind(0), exp_avg.unbind(0), exp_avg_sq.unbind(0)
    losses = torch.empty(iterations, R, dtype=dt, device=dev)
    b1, b2 = hyper["betas"]
    ones = torch.ones(R, B, 1, dtype=dt, device=dev)  # the activations' ones column
    steps = _scripted(_stacked_steps) if scripted else _stacked_steps

    def run(i, step_rows, loss_rows) -> None:
        """The steps of minibatch rows i [n, R, B] with Adam step counts step_rows [n, R]; the
        losses into loss_rows [n, R]."""
        steps(xs1[i], neg_mus[i], P2[i], W_t, W_no_bias, dW, list(thetas), list(grads), list(m1s), list(m2s),
              list(step_rows.unbind(0)), loss_rows, ones, hyper["lr"], b1, b2, hyper["weight_decay"], hyper["eps"])

    chunk = max(1, min(int(chunk), iterations))
    idx_buf, step_buf, loss_buf = idx[:chunk].clone(), step_at[:chunk].clone(), losses[:chunk].clone()

    def load(start, stop):
        idx_buf.copy_(idx[start:stop])
        step_buf.copy_(step_at[start:stop])

    with torch.inference_mode():
        _run_chunks(iterations, chunk, lambda start, stop: run(idx[start:stop], step_at[start:stop], losses[start:stop]),
                    capture, load, lambda: run(idx_buf, step_buf, loss_buf),
                    lambda start, stop: losses[start:stop].copy_(loss_buf))
    return losses.t().mul(0.5)


def _stacked_steps(Xc: torch.Tensor, Mc: torch.Tensor, Pc: torch.Tensor, W_t: List[torch.Tensor],
                   W_no_bias: List[torch.Tensor], dW: List[torch.Tensor], thetas: List[torch.Tensor],
                   grads: List[torch.Tensor], m1s: List[torch.Tensor], m2s: List[torch.Tensor],
                   step_rows: List[torch.Tensor], loss_rows: torch.Tensor, ones: torch.Tensor, lr: float,
                   beta1: float, beta2: float, weight_decay: float, eps: float) -> None:
    """Xc.shape[0] steps of `stacked_adam_loop`: minibatches Xc [n, R, B, dX + 1] (ones column
    included), Mc [n, R, B, dU] (-mu), Pc [n, R, B, dU, dU] (2/B P); step_rows[j] [R] Adam's
    counts of step j; losses into loss_rows [n, R]; ones [R, B, 1]. Eager, or compiled by
    `_scripted` (the same ops)."""
    L = len(W_t)
    for j in range(Xc.shape[0]):
        a = Xc[j]
        acts: List[torch.Tensor] = []
        for l in range(L - 1):
            a = torch.cat([torch.bmm(a, W_t[l]).clamp_min_(0), ones], 2)
            acts.append(a)
        d = torch.baddbmm(Mc[j], a, W_t[L - 1])  # [R, B, dU]: mu_theta(x) - mu
        Pd = torch.matmul(Pc[j], d.unsqueeze(-1)).squeeze(-1)
        loss_rows[j].copy_((Pd * d).sum([1, 2]))
        gout = Pd
        for k in range(L):
            l = L - 1 - k
            src = Xc[j] if l == 0 else acts[l - 1]
            dW[l].copy_(torch.bmm(gout.transpose(1, 2), src))
            if l > 0:
                gout = torch.bmm(gout, W_no_bias[l]) * (acts[l - 1][:, :, :-1] > 0)
        # the parameter lists come from the caller (see `_steps`)
        torch._fused_adam_(thetas, grads, m1s, m2s, [], list(step_rows[j].unbind(0)), lr=lr, beta1=beta1,
                           beta2=beta2, weight_decay=weight_decay, eps=eps, amsgrad=False, maximize=False)
