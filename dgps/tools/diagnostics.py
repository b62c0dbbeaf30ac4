"""Why a run does or does not learn: measurements of the loop's pieces, iteration by iteration.

`python -m dgps.tools.diagnostics ITERATIONS [Hydra overrides...]` runs the loop (no pipeline, no
recording) and prints, after each iteration:

- model: the joint-state variance that the fitted (or analytic) dynamics predict for the controller
  that drew the samples, against the samples' own variance, and the predicted mean's error, at a
  few time steps (`model_check`). A model whose forward pass matches the samples gives ratios
  near 1; the trust region and the step rule are computed on this forward pass.
- controller: the new local controllers' gain norm, the fraction of their mean actions beyond the
  torque limits and the largest one, and how often a mean action changes sign from one step to the
  next (`controller_check`; 0.5 for white noise, near 0 for smooth torques).
- imitation: the global policy's rms error against its supervised targets, beside the targets'
  own rms (`imitation_check`); with `--fit` (and for algo=trajopt, which trains no network) a
  fresh network is fitted to the last iteration's targets first.

RESULTS.md ("Learning") quotes these numbers. Shapes: M conditions, N samples, T steps.
"""
from __future__ import annotations

import argparse
import sys

import torch

from dgps.algo import mdgps
from dgps.algo.components import build
from dgps.run.callbacks import PhaseTimer
from dgps.config import ConfigError, compose
from dgps.lqg.forward import state_marginals
from dgps.policy.network import GlobalPolicy, make_optimizer, supervised_step, supervised_targets

TIMES = (1, 50, 150, 300, 450)


def model_check(policy, dynamics, samples, n_joints: int, times=TIMES) -> dict:
    """Predicted against sampled joint-position variance (summed over joints, mean over
    conditions) and the predicted mean's error |mu_q - mean q| at `times`.

    policy: the LinearGaussianPolicy that drew `samples` [M, N, T, ...]; dynamics: fitted to them.
    Returns {"t": [...], "pred_var": [...], "sample_var": [...], "mean_err": [...]} (floats)."""
    mu_x, S_x = state_marginals(policy.K, policy.k, policy.cov, dynamics)
    x = samples.x.to(torch.float64)
    q = slice(0, n_joints)
    pred = S_x.diagonal(dim1=-2, dim2=-1)[..., q].sum(-1)  # [M, T]
    emp = x[..., q].var(1, correction=1).sum(-1)  # [M, T]
    err = (mu_x[..., q] - x[..., q].mean(1)).norm(dim=-1)  # [M, T]
    ts = [t for t in times if t < x.shape[2]]
    return {"t": ts, "pred_var": [float(pred[:, t].mean()) for t in ts],
            "sample_var": [float(emp[:, t].mean()) for t in ts], "mean_err": [float(err[:, t].mean()) for t in ts]}


def sign_flip_rate(u: torch.Tensor) -> float:
    """Fraction of consecutive steps whose action component changes sign: u [..., T, dU]."""
    a, b = u[..., :-1, :], u[..., 1:, :]
    return float(((a * b) < 0).to(torch.float64).mean())


def controller_check(policy, samples, torque_limit: torch.Tensor) -> dict:
    """The controller's mean actions K_t xbar_t + k_t at the samples' mean states [M, T, dU]:
    gain norm (mean over M, T), fraction and largest magnitude beyond the limits, sign-flip rate."""
    xm = samples.x.to(torch.float64).mean(1)  # [M, T, dX]
    u = torch.einsum("mtij,mtj->mti", policy.K, xm) + policy.k
    lim = torch.as_tensor(torque_limit, dtype=torch.float64)
    return {"gain_norm": float(policy.K.norm(dim=(-2, -1)).mean()),
            "beyond_limit": float((u.abs() > lim).to(torch.float64).mean()),
            "max_abs": float(u.abs().max()), "sign_flips": sign_flip_rate(u)}


def imitation_check(network, samples, policy, torque_limit=None) -> dict:
    """rms over sample states of |mu_theta(x) - target| and of |target| (N m), targets as in the
    supervised step (`dgps.policy.network.supervised_targets`)."""
    x, mu, _ = supervised_targets(samples, policy, action_limit=torque_limit)
    with torch.no_grad():
        err = network(x).to(torch.float64) - mu
    return {"error_rms": float(err.pow(2).sum(-1).mean().sqrt()), "target_rms": float(mu.pow(2).sum(-1).mean().sqrt())}


def _fmt(v) -> str:
    return f"{v:.3g}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dgps.tools.diagnostics", description=__doc__.split("\n\n")[0])
    ap.add_argument("iterations", type=int, help="iterations of the loop to run and measure")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. algo=trajopt seed=1")
    ap.add_argument("--fit", action="store_true", help="fit a fresh network to the last targets and report it")
    args = ap.parse_args(argv)
    if args.iterations < 1:
        ap.error(f"iterations: expected >= 1, got {args.iterations}")
    fixed = ["record=false", "figures=false", "progress=false", "pipeline=false", f"iterations={args.iterations}"]
    try:
        cfg = compose([*args.overrides, *fixed])
    except ConfigError as e:
        print(str(e), file=sys.stderr)
        return 2
    comp = build(cfg)
    opt = make_optimizer(comp.policy, lr=cfg.task.policy.lr,
                         weight_decay=cfg.task.policy.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    st = mdgps.initial_state(comp)
    lim = comp.robot.torque_limit if cfg.algo.clip_targets else None
    n = comp.robot.n_joints
    print(f"# dgps.tools.diagnostics: {cfg.task.name} {cfg.algo.name} dynamics={cfg.dynamics.kind} seed={cfg.seed} "
          f"T={cfg.horizon} N={cfg.samples}; overrides: {' '.join(args.overrides) or '(none)'}")
    out = None
    for _ in range(args.iterations):
        drew = st.local
        st, out = mdgps.iteration(comp, st, opt, gen, PhaseTimer())
        m, s = out["metrics"], out["samples"]
        mc = model_check(drew, st.prev["dyn"], s, n)
        cc = controller_check(st.local, s, comp.robot.torque_limit)
        line = (f"it {m['iteration']:3d}  samples {m['sample_dist_train']:.3f} m"
                + (f"  policy {m['final_dist_train']:.3f} m" if "final_dist_train" in m else ""))
        print(line)
        print("   model  t " + " ".join(f"{t:>9d}" for t in mc["t"]))
        print("   predicted / sampled joint variance " + " ".join(
            f"{p / max(e, 1e-300):9.3g}" for p, e in zip(mc["pred_var"], mc["sample_var"]))
              + "   (sampled: " + " ".join(_fmt(e) for e in mc["sample_var"]) + ")")
        print("   predicted mean error [rad]         " + " ".join(f"{e:9.3g}" for e in mc["mean_err"]))
        print(f"   controller: gain norm {cc['gain_norm']:.3g}, mean actions beyond the limit "
              f"{100 * cc['beyond_limit']:.0f} % (largest {cc['max_abs']:.3g} N m), sign flips {cc['sign_flips']:.2f}")
        if cfg.algo.train_policy:
            ic = imitation_check(comp.policy, s, st.local, lim)
            print(f"   imitation: policy error rms {ic['error_rms']:.3g} N m against target rms {ic['target_rms']:.3g}")
    if args.fit or not cfg.algo.train_policy:
        s = out["samples"]
        x, mu, prec = supervised_targets(s, st.local, action_limit=lim)
        pc = cfg.task.policy
        torch.manual_seed(cfg.seed)
        net = GlobalPolicy(comp.task.dX, comp.task.dU, hidden=tuple(pc.hidden))
        supervised_step(net, x, mu, prec, iterations=pc.iterations, batch_size=pc.batch_size, lr=pc.lr,
                        generator=torch.Generator().manual_seed(cfg.seed),
                        optimizer=make_optimizer(net, lr=pc.lr, weight_decay=pc.weight_decay))
        ic = imitation_check(net, s, st.local, lim)
        comp.policy.load_state_dict(net.state_dict())
        _, dist = mdgps.sample_global(comp)
        print(f"fresh network fitted to the last targets ({pc.iterations} Adam steps): error rms "
              f"{ic['error_rms']:.3g} N m against target rms {ic['target_rms']:.3g}; its rollouts end "
              + ", ".join(f"{float(d):.3f}" for d in dist) + " m from the targets (train..., test...)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
