"""Global policy (dgps.policy.network) and its linearization pbar (dgps.policy.linearize)."""
import pytest
import torch

from dgps.policy.linearize import fit_linear_gaussian, linearize_policy
from dgps.lqg import LinearGaussianPolicy
from dgps.policy.network import (GlobalPolicy, closed_form_covariance, eq13_loss, supervised_step,
                         supervised_targets)
from dgps.task.sampling import SampleBatch

DT = torch.float64


def _spd(g, *shape, d):
    A = torch.randn(*shape, d, d, generator=g, dtype=DT)
    return A @ A.mT + 0.2 * torch.eye(d, dtype=DT)


def _teacher(seed=0, S=400, dX=4, dU=2):
    g = torch.Generator().manual_seed(seed)
    K = torch.randn(dU, dX, generator=g, dtype=DT)
    k = torch.randn(dU, generator=g, dtype=DT)
    x = 3.0 + 2.0 * torch.randn(S, dX, generator=g, dtype=DT)  # off-centre: standardization matters
    return x, x @ K.T + k, _spd(g, S, d=dU), K, k


def test_eq13_loss_matches_explicit_sum():
    x, mu, P, *_ = _teacher(1, S=20)
    pol = GlobalPolicy(4, 2, dtype=DT)
    pol.set_standardization(x)
    with torch.no_grad():
        d = pol(x) - mu
        ref = sum(float(d[s] @ P[s] @ d[s]) for s in range(20)) / 20
        assert abs(float(eq13_loss(pol, x, mu, P)) - ref) < 1e-10


def test_supervised_step_lowers_loss_and_recovers_linear_teacher():
    torch.manual_seed(0)
    x, mu, P, K, k = _teacher(2)
    pol = GlobalPolicy(4, 2, hidden=(40, 40), dtype=torch.float32)
    pol.set_standardization(x)
    with torch.no_grad():
        before = float(eq13_loss(pol, x.float(), mu, P))
    losses = supervised_step(pol, x, mu, P, iterations=200, batch_size=64, lr=2e-2,
                             generator=torch.Generator().manual_seed(0))
    assert losses.shape == (200,) and torch.isfinite(losses).all()
    with torch.no_grad():
        after = float(eq13_loss(pol, x.float(), mu, P))
        xt, mut, *_ = _teacher(3, S=200)  # held-out states of the same teacher
        rel = (pol(xt.float()).double() - (xt @ K.T + k)).norm() / (xt @ K.T + k).norm()
    assert after < 0.01 * before
    assert rel < 0.05


def test_linear_network_recovers_teacher_exactly():
    torch.manual_seed(0)
    x, mu, P, K, k = _teacher(4)
    pol = GlobalPolicy(4, 2, hidden=(), dtype=DT)
    supervised_step(pol, x, mu, P, iterations=800, batch_size=None, lr=5e-2)
    W, b = pol.net[0].weight.detach(), pol.net[0].bias.detach()
    K_hat = W / pol.x_std
    k_hat = b - K_hat @ pol.x_mean
    assert torch.allclose(K_hat, K, atol=1e-4) and torch.allclose(k_hat, k, atol=1e-4)


def test_precision_weighting_decides_the_compromise():
    # one state, two contradicting targets: the minimizer is the precision-weighted mean
    x = torch.zeros(2, 1, dtype=DT)
    mu = torch.tensor([[0.0], [1.0]], dtype=DT)
    P = torch.tensor([[[1.0]], [[3.0]]], dtype=DT)
    pol = GlobalPolicy(1, 1, hidden=(), dtype=DT)
    supervised_step(pol, x, mu, P, iterations=500, batch_size=None, lr=5e-2)
    assert abs(float(pol(x[:1]).detach()) - 0.75) < 1e-4


def test_closed_form_covariance_formula_and_optimality():
    g = torch.Generator().manual_seed(5)
    P = _spd(g, 50, d=3)
    full = closed_form_covariance(P)
    assert torch.allclose(full, torch.linalg.inv(P.mean(0)), atol=1e-12)
    diag = closed_form_covariance(P, diagonal=True)
    assert torch.allclose(diag, torch.diag(1.0 / P.mean(0).diagonal()), atol=1e-12)

    def term(S):  # eq. 13 covariance term: mean_s tr(P_s S) - logdet S
        return float(torch.einsum("sij,ji->s", P, S).mean() - torch.logdet(S))

    for _ in range(5):
        E = 1e-3 * torch.randn(3, 3, generator=g, dtype=DT)
        assert term(full) <= term(full + E @ E.T + 1e-4 * torch.eye(3, dtype=DT))
        dd = torch.diag(1e-3 * torch.randn(3, generator=g, dtype=DT))
        assert term(diag) <= term(diag + dd)


def test_closed_form_covariance_floor_is_the_constrained_minimizer():
    g = torch.Generator().manual_seed(6)
    D = torch.tensor([1.0, 30.0, 900.0], dtype=DT).sqrt().diag()
    P = D @ _spd(g, 40, d=3) @ D  # SPD, with precisions of very different sizes per action
    floor = 0.5 / float(P.mean(0).diagonal().median())  # binds for some entries, not all
    assert torch.equal(closed_form_covariance(P, diagonal=True, min_var=0.0),
                       closed_form_covariance(P, diagonal=True))

    def term(S):  # eq. 13 covariance term: mean_s tr(P_s S) - logdet S
        return float(torch.einsum("sij,ji->s", P, S).mean() - torch.logdet(S))

    diag = closed_form_covariance(P, diagonal=True, min_var=floor)
    free = torch.diag(1.0 / P.mean(0).diagonal())
    assert (diag.diagonal() >= floor - 1e-15).all()
    assert (diag.diagonal() > free.diagonal()).any() and (diag.diagonal() == free.diagonal()).any()
    full = closed_form_covariance(P, min_var=floor)
    assert torch.linalg.eigvalsh(full).min() >= floor - 1e-12
    assert torch.linalg.eigvalsh(torch.linalg.inv(P.mean(0))).min() < floor  # the floor binds
    for _ in range(20):  # no feasible perturbation does better
        dd = torch.diag(1e-3 * torch.randn(3, generator=g, dtype=DT))
        if (diag + dd).diagonal().min() >= floor:
            assert term(diag) <= term(diag + dd)
        E = 1e-3 * torch.randn(3, 3, generator=g, dtype=DT)
        cand = full + 0.5 * (E + E.T)
        if torch.linalg.eigvalsh(cand).min() >= floor:
            assert term(full) <= term(cand) + 1e-12
    with pytest.raises(ValueError, match="min_var"):
        closed_form_covariance(P, min_var=-1.0)


def _samples(M=2, N=7, T=3, dX=4, dU=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(M, N, T, dX, generator=g, dtype=DT)
    u = torch.randn(M, N, T, dU, generator=g, dtype=DT)
    cost = torch.rand(M, N, T, generator=g, dtype=DT)
    return SampleBatch(x, u, cost)


def test_supervised_targets_and_drop_worst():
    s = _samples()
    g = torch.Generator().manual_seed(1)
    loc = LinearGaussianPolicy(torch.randn(2, 3, 2, 4, generator=g, dtype=DT),
                               torch.randn(2, 3, 2, generator=g, dtype=DT), _spd(g, 2, 3, d=2))
    x, mu, prec = supervised_targets(s, loc)
    assert x.shape == (2 * 7 * 3, 4) and prec.shape == (42, 2, 2)
    # entry (m=1, n=4, t=2) in (m, n, t) order
    i = (1 * 7 + 4) * 3 + 2
    assert torch.allclose(mu[i], loc.K[1, 2] @ s.x[1, 4, 2] + loc.k[1, 2])
    assert torch.allclose(prec[i], torch.linalg.inv(loc.cov[1, 2]))
    x2, _, _ = supervised_targets(s, loc, drop_worst_k=2)
    assert x2.shape[0] == 2 * 5 * 3
    worst = s.total_cost().argsort(1, descending=True)[:, :2]
    kept = {tuple(r.tolist()) for r in x2}
    for m in range(2):
        for n in range(7):
            inside = tuple(s.x[m, n, 0].tolist()) in kept
            assert inside == (n not in worst[m].tolist())


def test_standardization_is_set_once_and_saved():
    s = _samples()
    pol = GlobalPolicy(4, 2)
    pol.set_standardization(s.x)
    mean = pol.x_mean.clone()
    pol.set_standardization(s.x + 100.0)  # no-op: computed once per run
    assert torch.equal(pol.x_mean, mean)
    other = GlobalPolicy(4, 2)
    other.load_state_dict(pol.state_dict())
    assert bool(other.standardized) and torch.equal(other.x_std, pol.x_std)
    assert torch.equal(other(s.x.float()), pol(s.x.float()))


def _linear_net(dX, dU, seed):
    torch.manual_seed(seed)
    pol = GlobalPolicy(dX, dU, hidden=(), dtype=DT)
    pol.set_standardization(torch.randn(50, dX, dtype=DT) * 2 + 1)
    W, b = pol.net[0].weight.detach(), pol.net[0].bias.detach()
    K = W / pol.x_std
    return pol, K, b - K @ pol.x_mean


def test_pbar_regression_recovers_linear_network():
    pol, K, k = _linear_net(4, 2, 0)
    s = _samples(N=7)  # N > dX: identifiable without a prior
    cov = 0.1 * torch.eye(2, dtype=DT)
    pb = linearize_policy(pol, s, cov, method="regression", prior_strength=0.0)
    assert torch.allclose(pb.K, K.expand_as(pb.K), atol=1e-7)
    assert torch.allclose(pb.k, k.expand_as(pb.k), atol=1e-7)
    assert torch.allclose(pb.cov, cov.expand(2, 3, 2, 2))
    jac = linearize_policy(pol, s, cov, method="jacobian")
    assert torch.allclose(jac.K, pb.K, atol=1e-7) and torch.allclose(jac.k, pb.k, atol=1e-7)
    # few samples (N = 2 < dX): the Jacobian prior keeps the regression exact
    s2 = _samples(N=2, seed=3)
    pj = linearize_policy(pol, s2, cov, prior="jacobian", prior_strength=1e-4)
    assert torch.allclose(pj.K, K.expand_as(pj.K), atol=1e-9)


def test_pbar_jacobian_matches_finite_differences_on_mlp():
    torch.manual_seed(1)
    pol = GlobalPolicy(3, 2, hidden=(16, 16), dtype=DT)
    s = _samples(M=1, N=3, T=2, dX=3, dU=2, seed=4)
    pol.set_standardization(s.x)
    pb = linearize_policy(pol, s, 0.1 * torch.eye(2, dtype=DT), method="jacobian")
    h = 1e-6
    J = torch.zeros(2, 3, dtype=DT)
    for n in range(3):
        for j in range(3):
            e = torch.zeros(3, dtype=DT)
            e[j] = h
            x = s.x[0, n, 1]
            J[:, j] += ((pol(x + e) - pol(x - e)) / (2 * h)).detach() / 3
    assert torch.allclose(pb.K[0, 1], J, atol=1e-6)
    mean_out = pol(s.x[0, :, 1]).detach().mean(0)
    assert torch.allclose(pb.K[0, 1] @ s.x[0, :, 1].mean(0) + pb.k[0, 1], mean_out, atol=1e-10)


def test_regression_prior_pulls_unidentified_directions_to_k0():
    # all samples share x at t: nothing identifies K, so K = K0 and k passes through the mean
    x = torch.ones(1, 3, 1, 2, dtype=DT)
    y = torch.tensor([1.0, 2.0, 3.0], dtype=DT).reshape(1, 3, 1, 1)
    K0 = torch.tensor([[[[0.5, -1.0]]]], dtype=DT)
    K, k, res = fit_linear_gaussian(x, y, torch.ones(1, 3, dtype=torch.bool), 1e-4, K0=K0)
    assert torch.allclose(K, K0) and torch.allclose(K[0, 0] @ x[0, 0, 0] + k[0, 0], y.mean().reshape(1))
    assert torch.allclose(res, torch.tensor(2.0 / 3, dtype=DT).reshape(1, 1, 1, 1))


def test_bad_shapes_raise():
    pol = GlobalPolicy(4, 2)
    with pytest.raises(ValueError, match="mu_target"):
        supervised_step(pol, torch.zeros(5, 4), torch.zeros(5, 3), torch.eye(2).expand(5, 2, 2))
    with pytest.raises(ValueError, match="method"):
        linearize_policy(pol, _samples(), None, method="nope")


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_policy_pipeline():
    s = _samples().to("cuda")
    pol = GlobalPolicy(4, 2, device="cuda")
    g = torch.Generator().manual_seed(0)
    loc = LinearGaussianPolicy(torch.randn(2, 3, 2, 4, generator=g, dtype=DT).cuda(),
                               torch.randn(2, 3, 2, generator=g, dtype=DT).cuda(),
                               _spd(g, 2, 3, d=2).cuda())
    x, mu, prec = supervised_targets(s, loc)
    losses = supervised_step(pol, x, mu, prec, iterations=50, generator=torch.Generator().manual_seed(0))
    assert losses.device.type == "cuda" and torch.isfinite(losses).all()
    pol.action_cov.copy_(closed_form_covariance(prec))
    for m in ("regression", "jacobian"):
        pb = linearize_policy(pol, s, method=m)
        assert pb.K.device.type == "cuda" and torch.isfinite(pb.K).all()


def test_hand_written_gradient_equals_autograd():
    # the supervised step's manual MLP backward pass (policy._eq13_step_grads) against autograd
    from dgps.policy.network import _eq13_step_grads, _linear_layers

    g = torch.Generator().manual_seed(3)
    pol = GlobalPolicy(5, 2, hidden=(7, 6, 4), dtype=torch.float64)
    x = torch.randn(9, 5, generator=g, dtype=torch.float64)
    mu = torch.randn(9, 2, generator=g, dtype=torch.float64)
    A = torch.randn(9, 2, 2, generator=g, dtype=torch.float64)
    P = A @ A.mT + 0.1 * torch.eye(2, dtype=torch.float64)
    lins = _linear_layers(pol)
    loss_ref = eq13_loss(pol.net, x, mu, P)
    grads_ref = torch.autograd.grad(loss_ref, [p for lin in lins for p in (lin.weight, lin.bias)])
    for lin in lins:
        lin.weight.grad = torch.zeros_like(lin.weight)
        lin.bias.grad = torch.zeros_like(lin.bias)
    with torch.no_grad():
        loss = _eq13_step_grads(lins, x, mu, P)
    assert torch.allclose(loss, loss_ref, rtol=1e-12)
    got = [p.grad for lin in lins for p in (lin.weight, lin.bias)]
    for a, b in zip(got, grads_ref):
        assert torch.allclose(a, b, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("weight_decay", [1e-3, 0.005, 0.0])
@pytest.mark.parametrize("hidden, batch_size", [((5,), 6), ((7, 6), None), ((), 4)])
def test_packed_adam_loop_equals_plain_optimizer_steps(hidden, batch_size, weight_decay):
    # policy._train_packed (parameters and Adam moments in one flat vector, bias folded into the
    # products) against the plain loop (hand-written gradient, then Adam.step()) on the same
    # minibatches: losses, parameters and Adam state agree, over two calls (fresh, then warm state)
    from dgps.policy.network import _packed_adam_applies, _linear_layers, make_optimizer

    g = torch.Generator().manual_seed(4)
    x = torch.randn(30, 4, generator=g, dtype=DT)
    mu = torch.randn(30, 2, generator=g, dtype=DT)
    P = _spd(g, 30, d=2)
    nets = [GlobalPolicy(4, 2, hidden=hidden, dtype=DT) for _ in range(2)]
    nets[1].load_state_dict(nets[0].state_dict())
    opts = [make_optimizer(nets[0], lr=1e-2, weight_decay=weight_decay),
            torch.optim.Adam(nets[1].parameters(), lr=1e-2, weight_decay=weight_decay)]  # not fused: plain
    assert _packed_adam_applies(opts[0], _linear_layers(nets[0]))
    assert not _packed_adam_applies(opts[1], _linear_layers(nets[1]))
    for call in range(2):
        losses = [supervised_step(n, x, mu, P, iterations=9, batch_size=batch_size, optimizer=o,
                                  generator=torch.Generator().manual_seed(call)) for n, o in zip(nets, opts)]
        assert torch.allclose(losses[0], losses[1], rtol=1e-12, atol=0)
        for a, b in zip(nets[0].parameters(), nets[1].parameters()):
            assert torch.allclose(a, b, rtol=1e-12, atol=1e-15)
        for pa, pb in zip(nets[0].parameters(), nets[1].parameters()):
            sa, sb = opts[0].state[pa], opts[1].state[pb]
            assert float(sa["step"]) == float(sb["step"]) == 9 * (call + 1)
            for k in ("exp_avg", "exp_avg_sq"):
                assert sa[k].shape == pa.shape and sa[k].is_contiguous()
                assert torch.allclose(sa[k], sb[k], rtol=1e-12, atol=1e-18)
    # the written-back state is the optimizer's own: a plain step afterwards works
    for p in nets[0].parameters():
        p.grad = torch.ones_like(p)
    opts[0].step()
    assert float(opts[0].state[next(nets[0].parameters())]["step"]) == 19


def test_zero_supervised_iterations_leave_policy_and_optimizer_alone():
    from dgps.policy.network import make_optimizer

    x, mu, P, *_ = _teacher(5, S=10)
    pol = GlobalPolicy(4, 2, hidden=(3,), dtype=DT)
    before = [p.clone() for p in pol.parameters()]
    opt = make_optimizer(pol)
    assert supervised_step(pol, x, mu, P, iterations=0, optimizer=opt).shape == (0,)
    assert all(torch.equal(a, b) for a, b in zip(before, pol.parameters())) and not opt.state


def test_rollout_fn_is_bitwise_the_forward_pass_and_follows_updates():
    torch.manual_seed(0)
    pol = GlobalPolicy(6, 2, (8, 5))
    x = torch.randn(40, 6, dtype=torch.float64)
    pol.set_standardization(x)
    fn = pol.rollout_fn()
    with torch.no_grad():
        assert torch.equal(fn(x), pol(x))
        # a supervised step updates the parameters in place: the function sees the new ones
        supervised_step(pol, x, torch.randn(40, 2, dtype=torch.float64),
                        torch.eye(2, dtype=torch.float64).expand(40, 2, 2), iterations=5)
        assert torch.equal(fn(x), pol(x))


def test_clip_precision_caps_the_trace_at_a_multiple_of_the_median_and_keeps_the_shape():
    from dgps.policy.network import clip_precision
    g = torch.Generator().manual_seed(0)
    A = torch.randn(9, 3, 3, generator=g, dtype=torch.float64)
    P = A @ A.mT + 0.1 * torch.eye(3, dtype=torch.float64)
    P[7] *= 1e4  # the collapsed covariance near a target
    P[8] *= 1e2
    tr = P.diagonal(dim1=-2, dim2=-1).sum(-1)
    out = clip_precision(P, 2.0)
    tr_out = out.diagonal(dim1=-2, dim2=-1).sum(-1)
    cap = 2.0 * tr.median()
    assert bool((tr_out <= cap * (1 + 1e-12)).all())
    big = tr > cap
    assert bool(big[7]) and bool(big[8])
    torch.testing.assert_close(tr_out[big], torch.full_like(tr_out[big], float(cap)))
    torch.testing.assert_close(out[~big], P[~big])  # below the cap: untouched
    # the shape (direction weighting) is kept: a positive multiple of the original
    ratio = out[7] / P[7]
    torch.testing.assert_close(ratio, torch.full_like(ratio, float(ratio[0, 0])))
    assert clip_precision(P, 0.0) is P
    torch.testing.assert_close(clip_precision(P, 1e9), P)
    with pytest.raises(ValueError, match="factor"):
        clip_precision(P, 0.5)


def _hand_adam_linear(W, b, xs, mu, P, steps, lr, wd, betas, eps):
    """Adam with coupled L2 on a linear network u = W xs + b, written out in float64 from the
    formulas: loss mean_s d' P_s d + wd (|W|^2 + |b|^2) / 2, d = W xs_s + b - mu_s (full batch).
    Returns W, b after `steps` updates."""
    b1, b2 = betas
    theta = torch.cat([W, b[:, None]], 1).clone()  # [dU, dX + 1]
    m, v = torch.zeros_like(theta), torch.zeros_like(theta)
    X1 = torch.cat([xs, torch.ones(xs.shape[0], 1, dtype=DT)], 1)  # [S, dX + 1]
    S = xs.shape[0]
    for t in range(1, steps + 1):
        d = X1 @ theta.T - mu                               # [S, dU]
        grad = 2.0 / S * torch.einsum("sij,sj,sk->ik", P, d, X1) + wd * theta
        m = b1 * m + (1 - b1) * grad
        v = b2 * v + (1 - b2) * grad * grad
        mhat, vhat = m / (1 - b1 ** t), v / (1 - b2 ** t)
        theta = theta - lr * mhat / (vhat.sqrt() + eps)
    return theta[:, :-1], theta[:, -1]


@pytest.mark.parametrize("trainer", ["packed", "plain"])
def test_weight_decay_adam_steps_match_the_hand_computed_update(trainer):
    # the authors' L2 term (task.policy.weight_decay): gradient + wd * w on weights and biases. A
    # large eps makes Adam's step depend on the gradient's size, not only its sign, so the decay
    # moves the parameters far more than the 1e-13 tolerance: the check sees the term itself
    from dgps.policy.network import supervised_trainer

    g = torch.Generator().manual_seed(11)
    S, dX, dU = 25, 3, 2
    x = torch.randn(S, dX, generator=g, dtype=DT)
    mu = 0.05 * torch.randn(S, dU, generator=g, dtype=DT)
    P = _spd(g, S, d=dU)
    lr, wd, betas, eps, steps = 1e-2, 0.5, (0.9, 0.999), 1e-1, 3
    out = {}
    for decay in (wd, 0.0):
        pol = GlobalPolicy(dX, dU, hidden=(), dtype=DT)
        with torch.no_grad():
            pol.net[0].weight.copy_(torch.randn(dU, dX, generator=torch.Generator().manual_seed(1), dtype=DT))
            pol.net[0].bias.copy_(torch.tensor([0.7, -0.4], dtype=DT))
        pol.set_standardization(x)
        W0, b0 = pol.net[0].weight.detach().clone(), pol.net[0].bias.detach().clone()
        xs = (x - pol.x_mean) / pol.x_std
        opt = torch.optim.Adam(pol.parameters(), lr=lr, betas=betas, eps=eps, weight_decay=decay, fused=True)
        supervised_step(pol, x, mu, P, iterations=steps, batch_size=None, optimizer=opt,
                        trainer=supervised_trainer(trainer))
        W_ref, b_ref = _hand_adam_linear(W0, b0, xs, mu, P, steps, lr, decay, betas, eps)
        assert torch.allclose(pol.net[0].weight, W_ref, rtol=0, atol=1e-13)
        assert torch.allclose(pol.net[0].bias, b_ref, rtol=0, atol=1e-13)
        out[decay] = torch.cat([pol.net[0].weight.detach() - W0, (pol.net[0].bias.detach() - b0)[:, None]], 1)
    assert float((out[wd] - out[0.0]).abs().max()) > 1e-4


def test_weight_decay_is_the_gradient_of_the_authors_l2_term():
    # the packed fused-Adam loop with weight_decay = 0.005 against plain Adam without decay on the
    # autograd gradient of the loss plus the authors' term 0.005 sum w^2 / 2 (tf.nn.l2_loss) over
    # every parameter, biases included
    g = torch.Generator().manual_seed(12)
    x = torch.randn(20, 4, generator=g, dtype=DT)
    mu = torch.randn(20, 2, generator=g, dtype=DT)
    P = _spd(g, 20, d=2)
    torch.manual_seed(0)
    a = GlobalPolicy(4, 2, hidden=(6,), dtype=DT)
    b = GlobalPolicy(4, 2, hidden=(6,), dtype=DT)
    b.load_state_dict(a.state_dict())
    for pol in (a, b):
        pol.set_standardization(x)
    from dgps.policy.network import make_optimizer

    opt_a = make_optimizer(a, lr=1e-2, weight_decay=0.005)
    supervised_step(a, x, mu, P, iterations=4, batch_size=None, optimizer=opt_a)
    opt_b = torch.optim.Adam(b.parameters(), lr=1e-2)  # no decay: the L2 term in the loss instead
    for _ in range(4):
        opt_b.zero_grad()
        loss = eq13_loss(b, x, mu, P) + 0.005 * sum((p * p).sum() / 2 for p in b.parameters())
        loss.backward()
        opt_b.step()
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.allclose(pa, pb, rtol=0, atol=1e-12)
