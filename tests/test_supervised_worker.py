"""The supervised step's Adam loop in a child process (dgps.policy.worker): bitwise the
in-process loop, errors raised in the parent, a dead child replaced."""
import pytest
import torch

from dgps.policy.network import GlobalPolicy, make_optimizer, supervised_step
from dgps.policy.worker import SupervisedWorker, WorkerError


def _problem(S=600, dX=7, dU=3):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(S, dX, generator=g, dtype=torch.float64)
    mu = torch.randn(S, dU, generator=g, dtype=torch.float64)
    A = torch.randn(S, dU, dU, generator=g, dtype=torch.float64)
    return x, mu, A @ A.mT + torch.eye(dU, dtype=torch.float64)


def _train(worker, calls=(300, 40), batch_size=64, hidden=(16, 16), weight_decay=0.0):
    x, mu, P = _problem()
    torch.manual_seed(1)
    pol = GlobalPolicy(x.shape[1], mu.shape[1], hidden)
    opt = make_optimizer(pol, weight_decay=weight_decay)
    gen = torch.Generator().manual_seed(3)
    losses = torch.cat([supervised_step(pol, x, mu, P, iterations=n, batch_size=batch_size, generator=gen,
                                        optimizer=opt, worker=worker) for n in calls])
    return losses, pol.state_dict(), opt.state_dict()["state"]


@pytest.fixture(scope="module")
def worker():
    with SupervisedWorker(threads=torch.get_num_threads()) as w:
        yield w


@pytest.mark.parametrize("batch_size, weight_decay", [(64, 0.0), (None, 0.0), (64, 0.005)])
def test_worker_is_bitwise_the_in_process_loop(worker, batch_size, weight_decay):
    ref = _train(None, batch_size=batch_size, weight_decay=weight_decay)
    got = _train(worker, batch_size=batch_size, weight_decay=weight_decay)
    assert torch.equal(ref[0], got[0])
    assert ref[1].keys() == got[1].keys() and all(torch.equal(ref[1][k], got[1][k]) for k in ref[1])
    # Adam's moments and step counts too: the next call continues from them
    assert ref[2].keys() == got[2].keys()
    for k in ref[2]:
        assert all(torch.equal(ref[2][k][n], got[2][k][n]) for n in ("step", "exp_avg", "exp_avg_sq"))
    assert float(got[2][0]["step"]) == 340


def test_an_error_in_the_child_is_raised_with_its_traceback(worker):
    theta = torch.zeros(10, dtype=torch.float64)
    bad_shapes = [(4, 7)]  # 4 * 8 = 32 parameters, not 10
    args = (theta, theta.clone(), theta.clone(), torch.zeros(()), bad_shapes, torch.zeros(5, 7, dtype=torch.float64),
            torch.zeros(5, 4, dtype=torch.float64), torch.zeros(5, 4, 4, dtype=torch.float64), None, 3, 3,
            dict(lr=1e-3, betas=(0.9, 0.999), eps=1e-8, weight_decay=0.0))
    with pytest.raises(WorkerError, match="Traceback"):
        worker.run(*args)
    # and the worker still serves the next call
    assert torch.equal(_train(worker)[0], _train(None)[0])


def test_a_dead_child_is_replaced():
    with SupervisedWorker(threads=1) as w:
        first = w._proc
        first.kill()
        first.wait()
        ref, got = _train(None), _train(w)
        assert w._proc is not first and w._proc.poll() is None
        assert torch.equal(ref[0], got[0])


def test_bad_thread_count_is_refused():
    with pytest.raises(ValueError, match="threads"):
        SupervisedWorker(threads=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n_layers", [1, 2, 3, 4])
def test_scripted_steps_are_bitwise_the_eager_loop(dtype, n_layers):
    # TorchScript once dropped the fused-Adam call as dead code (a mutation through a list built
    # inside the script): compare every output, the moments included, over several chunks
    from dgps.policy.packed_adam import packed_adam_loop

    g = torch.Generator().manual_seed(n_layers)
    S, dX, H, dU, n, B = 300, 5, 9, 3, 70, 32
    shapes = ([(H, dX)] + [(H, H)] * (n_layers - 2) + [(dU, H)]) if n_layers > 1 else [(dU, dX)]
    theta0 = torch.randn(sum(o * (i + 1) for o, i in shapes), generator=g, dtype=dtype) * 0.5
    xs, mus = torch.randn(S, dX, generator=g, dtype=dtype), torch.randn(S, dU, generator=g, dtype=dtype)
    A = torch.randn(S, dU, dU, generator=g, dtype=dtype)
    P = A @ A.mT + torch.eye(dU, dtype=dtype)
    idx = torch.randint(S, (n, B), generator=g)
    hyper = dict(lr=1e-2, betas=(0.9, 0.99), eps=1e-8, weight_decay=0.01)
    outs = []
    for scripted in (False, True):
        theta, m1, m2 = theta0.clone(), torch.zeros_like(theta0), torch.zeros_like(theta0)
        losses = packed_adam_loop(theta, m1, m2, torch.tensor(5.0), shapes, xs, mus, P, idx, n, 16, hyper,
                                  scripted=scripted)
        outs.append((losses, theta, m1, m2))
    assert not torch.equal(outs[1][1], theta0) and bool((outs[1][3] > 0).any())
    for a, b in zip(*outs):
        assert torch.equal(a, b)


def test_scripted_stacked_steps_are_bitwise_the_eager_loop():
    # the worker runs the stacked loop of a batch scripted: every output bitwise the eager loop's
    from dgps.policy.packed_adam import stacked_adam_loop

    g = torch.Generator().manual_seed(9)
    shapes = [(9, 5), (9, 9), (3, 9)]
    n_par = sum(o * (i + 1) for o, i in shapes)
    xs = [torch.randn(S, 5, generator=g) for S in (80, 120)]
    mus = [torch.randn(x.shape[0], 3, generator=g) for x in xs]
    P = [(lambda A: A @ A.mT + torch.eye(3))(torch.randn(x.shape[0], 3, 3, generator=g)) for x in xs]
    idx = [torch.randint(x.shape[0], (50, 16), generator=g) for x in xs]
    theta0 = 0.5 * torch.randn(2, n_par, generator=g)
    hyper = dict(lr=1e-2, betas=(0.9, 0.99), eps=1e-8, weight_decay=0.01)
    outs = []
    for scripted in (False, True):
        theta, m1, m2 = theta0.clone(), torch.zeros_like(theta0), torch.zeros_like(theta0)
        losses = stacked_adam_loop(theta, m1, m2, torch.tensor([0.0, 3.0]), shapes, xs, mus, P, idx, 50, 12,
                                   hyper, scripted=scripted)
        outs.append((losses, theta, m1, m2))
    assert not torch.equal(outs[1][1], theta0) and bool((outs[1][3] > 0).any())
    for a, b in zip(*outs):
        assert torch.equal(a, b)


def test_a_child_that_cannot_start_falls_back_to_this_process(monkeypatch):
    import sys

    from dgps.policy.worker import WorkerExited

    with SupervisedWorker(threads=1) as w:
        w._proc.kill()
        w._proc.wait()
        monkeypatch.setattr(sys, "executable", "/bin/false")  # every restart exits at once
        with pytest.raises(WorkerExited, match="exited"):
            w.run(torch.zeros(1))
        with pytest.warns(UserWarning, match="in this process"):
            got = _train(w)
        ref = _train(None)
        assert torch.equal(ref[0], got[0])
        assert all(torch.equal(ref[1][k], got[1][k]) for k in ref[1])


def test_weight_decay_reaches_the_worker(worker):
    # task.policy.weight_decay travels with the optimizer's hyperparameters: the worker's result
    # with decay differs from the one without, and equals the in-process loop's (above)
    with_decay, without = _train(worker, weight_decay=0.005), _train(worker)
    assert not torch.equal(with_decay[1]["net.0.weight"], without[1]["net.0.weight"])
    # the decay pulls the weights towards zero: smaller norm after the same minibatches
    norm = lambda sd: sum(float(sd[k].norm() ** 2) for k in sd if k.startswith("net."))  # noqa: E731
    assert norm(with_decay[1]) < norm(without[1])
