"""The supervised loop replayed from a CUDA graph (`packed_adam.graphed_adam_loop`,
accel.supervised=graphed) against the packed loop it replays: bitwise the same parameters,
moments and losses. Without a GPU the capture is replaced by the body itself, which checks the
bookkeeping a replay depends on (static buffers loaded per chunk, losses copied out, the eager
first and last chunks); the cuda tests capture for real."""
import pytest
import torch

from dgps.policy.packed_adam import graphed_adam_loop, packed_adam_loop, stacked_adam_loop

SHAPES = [(8, 5), (8, 8), (2, 8)]
HYPER = dict(lr=1e-2, betas=(0.9, 0.999), eps=1e-8, weight_decay=1e-3)


def _problem(S=40, iterations=60, B=16, full_batch=False, device="cpu", seed=3):
    g = torch.Generator().manual_seed(seed)
    n = sum(o * (i + 1) for o, i in SHAPES)
    P = torch.randn(S, 2, 2, generator=g)
    args = dict(theta=0.3 * torch.randn(n, generator=g), xs=torch.randn(S, 5, generator=g),
                mus=torch.randn(S, 2, generator=g), P=P @ P.mT + torch.eye(2),
                idx=None if full_batch else torch.randint(S, (iterations, B), generator=g))
    return {k: (None if v is None else v.to(device)) for k, v in args.items()}


def _run(loop, r, iterations, chunk, **kw):
    t = r["theta"].clone()
    m1, m2 = torch.zeros_like(t), torch.zeros_like(t)
    step = torch.tensor(4.0, device=t.device)  # a resumed optimizer: Adam's count does not start at 0
    losses = loop(t, m1, m2, step, SHAPES, r["xs"], r["mus"], r["P"], r["idx"], iterations, chunk, HYPER, **kw)
    return t, m1, m2, losses


class _Counting:
    """A stand-in capture: runs the body on replay and counts captures and replays."""

    def __init__(self):
        self.captures = self.replays = 0

    def __call__(self, body):
        self.captures += 1

        def replay():
            self.replays += 1
            body()
        return replay


@pytest.mark.parametrize("iterations,chunk,full_batch", [(60, 7, False), (63, 7, False), (60, 60, False),
                                                          (5, 7, False), (20, 1, False), (30, 8, True)])
def test_graphed_loop_bookkeeping_is_the_packed_loop_bitwise(iterations, chunk, full_batch):
    r = _problem(iterations=iterations, full_batch=full_batch)
    want = _run(packed_adam_loop, r, iterations, chunk)
    cap = _Counting()
    got = _run(graphed_adam_loop, r, iterations, chunk, capture=cap)
    for a, b in zip(want, got):
        assert torch.equal(a, b)
    full_chunks = iterations // chunk
    assert cap.captures == (1 if full_chunks >= 2 else 0)  # one capture, after the eager first chunk
    assert cap.replays == max(0, full_chunks - 1)
    assert not torch.equal(got[0], r["theta"])  # it trained


def test_a_capture_that_fails_runs_the_chunks_eagerly():
    """A capture that raises (an op the CUDA graph cannot record): a warning, then the same
    numbers from the eager loop, for the packed and the stacked loop."""
    def failing(body):
        raise RuntimeError("operation not permitted when stream is capturing")

    r = _problem(iterations=40)
    want = _run(packed_adam_loop, r, 40, 7)
    with pytest.warns(UserWarning, match="could not be captured as a CUDA graph.*running it eagerly"):
        got = _run(graphed_adam_loop, r, 40, 7, capture=failing)
    for a, b in zip(want, got):
        assert torch.equal(a, b)
    want = _stacked(40, 7)
    with pytest.warns(UserWarning, match="could not be captured"):
        got = _stacked(40, 7, capture=failing)
    for a, b in zip(want, got):
        assert torch.equal(a, b)


def _stacked(iterations, chunk, device="cpu", **kw):
    runs = [_problem(S=S, iterations=iterations, device=device, seed=s) for s, S in ((3, 40), (4, 57))]
    theta = torch.stack([r["theta"] for r in runs])
    m1, m2 = torch.zeros_like(theta), torch.zeros_like(theta)
    step = torch.tensor([0.0, 7.0], device=theta.device)
    losses = stacked_adam_loop(theta, m1, m2, step, SHAPES, [r["xs"] for r in runs], [r["mus"] for r in runs],
                               [r["P"] for r in runs], [r["idx"] for r in runs], iterations, chunk, HYPER, **kw)
    return theta, m1, m2, losses


@pytest.mark.parametrize("iterations,chunk", [(60, 7), (60, 60), (5, 7), (21, 1)])
def test_graphed_stacked_loop_bookkeeping_is_the_eager_stacked_loop_bitwise(iterations, chunk):
    want = _stacked(iterations, chunk)
    cap = _Counting()
    got = _stacked(iterations, chunk, capture=cap)
    for a, b in zip(want, got):
        assert torch.equal(a, b)
    assert cap.replays == max(0, iterations // chunk - 1)


def test_graphed_trainer_is_refused_off_cuda():
    from dgps.config import ConfigError, validate
    from dgps.policy.network import supervised_trainer
    from tests.loop_helpers import small_config

    with pytest.raises(ConfigError, match="accel.supervised = 'graphed'.*device=cuda"):
        validate(small_config("accel.supervised=graphed"))
    r = _problem()
    with pytest.raises(ValueError, match="accel.supervised: 'graphed' replays CUDA graphs"):
        supervised_trainer("graphed")(None, None, r["xs"], r["mus"], r["P"], r["idx"], 10, 5)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("iterations,chunk,full_batch", [(300, 50, False), (130, 50, False), (100, 25, True)])
def test_graphed_loop_on_cuda_is_the_packed_loop(iterations, chunk, full_batch):
    """The real capture: each replay runs the packed loop's kernels on the same buffers, so the
    parameters, moments and losses are the eager loop's, bitwise on one device."""
    r = _problem(S=500, iterations=iterations, B=128, full_batch=full_batch, device="cuda")
    want = _run(packed_adam_loop, r, iterations, chunk)
    got = _run(graphed_adam_loop, r, iterations, chunk)
    for a, b in zip(want, got):
        assert torch.equal(a, b), float((a - b).abs().max())


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_graphed_stacked_loop_on_cuda_is_the_eager_stacked_loop():
    from dgps.policy.packed_adam import cuda_graph

    want = _stacked(130, 20, device="cuda")
    got = _stacked(130, 20, device="cuda", capture=cuda_graph)
    for a, b in zip(want, got):
        assert torch.equal(a, b), float((a - b).abs().max())
