"""dgps.tools.diagnostics: each measurement against an independent computation."""
import pytest
import torch

from dgps.tools.diagnostics import controller_check, imitation_check, main, model_check, sign_flip_rate
from dgps.lqg import LinearGaussianPolicy
from tests.lqg_problems import random_problem
from dgps.task.sampling import SampleBatch


def _simulate(dyn, pol, N: int, seed: int = 0) -> torch.Tensor:
    """Monte-Carlo trajectories of `pol` under the linear-Gaussian `dyn`: x [M, N, T, dX]."""
    g = torch.Generator().manual_seed(seed)
    M, T, dX = dyn.M, dyn.T, dyn.dX
    x = dyn.x0_mean[:, None] + torch.randn(M, N, dX, generator=g, dtype=torch.float64) @ \
        torch.linalg.cholesky(dyn.x0_cov).mT
    out = []
    for t in range(T):
        out.append(x)
        u = torch.einsum("mij,mnj->mni", pol.K[:, t], x) + pol.k[:, t, None] + \
            torch.randn(M, N, pol.dU, generator=g, dtype=torch.float64) @ torch.linalg.cholesky(pol.cov[:, t]).mT
        z = torch.cat([x, u], -1)
        x = torch.einsum("mij,mnj->mni", dyn.F[:, t], z) + dyn.f[:, t, None] + \
            torch.randn(M, N, dX, generator=g, dtype=torch.float64) @ torch.linalg.cholesky(dyn.cov[:, t]).mT
    return torch.stack(out, 2)


def test_model_check_agrees_with_monte_carlo_on_an_exact_linear_system():
    dyn, _cost, pol, _g, _b = random_problem(M=2, T=30, dX=4, dU=2, seed=3)
    x = _simulate(dyn, pol, N=4000)
    s = SampleBatch(x, torch.zeros(*x.shape[:3], 2, dtype=torch.float64), torch.zeros(x.shape[:3], dtype=torch.float64))
    r = model_check(pol, dyn, s, n_joints=2, times=(1, 10, 29))
    for p, e in zip(r["pred_var"], r["sample_var"]):
        assert abs(p / e - 1) < 0.08, (p, e)
    assert max(r["mean_err"]) < 0.1
    # a model whose noise is too small (here: 1/10 of the true one) predicts too little variance
    quiet = type(dyn)(dyn.F, dyn.f, 0.1 * dyn.cov, dyn.x0_mean, dyn.x0_cov)
    quiet_pol = LinearGaussianPolicy(pol.K, pol.k, 0.1 * pol.cov)
    rq = model_check(quiet_pol, quiet, s, n_joints=2, times=(29,))
    assert rq["pred_var"][0] < 0.3 * rq["sample_var"][0]


def test_sign_flip_rate():
    alt = torch.tensor([1.0, -2.0, 3.0, -1.0, 2.0], dtype=torch.float64)[:, None]
    assert sign_flip_rate(alt) == 1.0
    assert sign_flip_rate(torch.ones(10, 2)) == 0.0
    white = torch.randn(20000, 3, generator=torch.Generator().manual_seed(0))
    assert abs(sign_flip_rate(white) - 0.5) < 0.02


def test_controller_check_reads_open_loop_actions():
    M, T, dX, dU = 1, 6, 4, 2
    k = torch.tensor([5.0, -5.0, 5.0, -5.0, 5.0, -5.0], dtype=torch.float64)[None, :, None].expand(M, T, dU)
    pol = LinearGaussianPolicy(torch.zeros(M, T, dU, dX, dtype=torch.float64), k.clone(),
                               torch.eye(dU, dtype=torch.float64).expand(M, T, dU, dU).clone())
    s = SampleBatch(torch.randn(M, 3, T, dX, dtype=torch.float64), torch.zeros(M, 3, T, dU, dtype=torch.float64),
                    torch.zeros(M, 3, T, dtype=torch.float64))
    c = controller_check(pol, s, torch.tensor([3.0, 6.0], dtype=torch.float64))
    assert c == {"gain_norm": 0.0, "beyond_limit": 0.5, "max_abs": 5.0, "sign_flips": 1.0}


def test_imitation_check_of_an_exact_and_a_zero_network():
    M, N, T, dX, dU = 2, 3, 5, 4, 2
    g = torch.Generator().manual_seed(1)
    K = torch.randn(dU, dX, generator=g, dtype=torch.float64)
    pol = LinearGaussianPolicy(K.expand(M, T, dU, dX).clone(), torch.zeros(M, T, dU, dtype=torch.float64),
                               torch.eye(dU, dtype=torch.float64).expand(M, T, dU, dU).clone())
    x = torch.randn(M, N, T, dX, generator=g, dtype=torch.float64)
    s = SampleBatch(x, torch.zeros(M, N, T, dU, dtype=torch.float64), torch.zeros(M, N, T, dtype=torch.float64))
    exact = imitation_check(lambda z: z @ K.mT, s, pol)
    zero = imitation_check(lambda z: torch.zeros(z.shape[0], dU, dtype=z.dtype), s, pol)
    assert exact["error_rms"] < 1e-12
    ref = (x @ K.mT).pow(2).sum(-1).mean().sqrt()
    assert abs(zero["error_rms"] - float(ref)) < 1e-12 and abs(zero["target_rms"] - float(ref)) < 1e-12


def test_cli_runs_a_tiny_loop_and_rejects_bad_input(capsys):
    assert main(["1", "algo=trajopt", "horizon=20", "samples=3"]) == 0
    out = capsys.readouterr().out
    assert "predicted / sampled joint variance" in out and "fresh network fitted" in out
    assert main(["1", "horizon=0"]) == 2
    with pytest.raises(SystemExit):
        main(["0"])
