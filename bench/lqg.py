"""Benchmark: batched `dualist_update` against a sequential reference of the original scheme.

    python -m bench.lqg [--device cpu] [--sizes 4,64,1024] [--threads 1] [--repeats 3]

Problem (documented generator `tests.lqg_problems.random_problem`, seed 0): the paper's planar size
M = 4, T = 500, dX = 12, dU = 3, float64; random stable time-varying dynamics, PSD costs (scaled by
0.003), prior a random TVLG, good / bad the prior with perturbed gains and offsets (covariance
2 I). At the eta-only (MDGPS) solution KL_bad is about 25 percent below xi, so omega and nu matter.
The bounds come from a known multiplier triple per condition: eps, chi, xi are the KLs of the
Lagrangian minimizer at (eta0, omega0, nu0) below, so the problem is feasible with all three
constraints active (eta is doubled for a condition whose Q_uu is not PD at the planted triple).

Sequential reference (`dgps.lqg.dual_reference.reference_update`, after the authors' scheme):
per condition, one LQG pass at a time (backward pass + forward pass + KLs for C = 1): log-space
bisection of eta over [1e-8, 1e16] with omega = nu = 0 until |KL_prior - eps| < 0.1 eps, then
projected Adam ascent on (log eta, omega, nu) with the dual gradient until all three constraints
hold to 10 percent, at most 500 passes. The reference runs on the torch sweep (a Python loop over t per pass, as the authors'
numpy code did); it is also timed on the fused Warp sweep, so that the table separates what the
search scheme gains from what the kernel gains. The batched solver is timed with both backends.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from dgps.lqg import dualist_update, evaluate_multipliers
from dgps.lqg.dual_reference import reference_update
from tests.lqg_problems import random_problem  # the solver tests' generator: one planted problem for both

ETA0 = [1.0, 1.5, 0.8, 1.2]
OMEGA0 = [0.1, 0.05, 0.08, 0.1]
NU0 = [0.4, 0.6, 0.3, 0.5]


def make_problem(M: int, device: str, T: int = 500, dX: int = 12, dU: int = 3, seed: int = 0):
    """(dynamics, cost, prior, good, bad), eps, chi, xi for M conditions (see module docstring)."""
    prob = random_problem(M=M, T=T, dX=dX, dU=dU, seed=seed, good_shift=0.3, bad_shift=0.3,
                          cost_scale=0.003, ref_var=2.0)
    prob = tuple(o.to(device) for o in prob)
    rep = lambda v: torch.tensor([v[i % len(v)] for i in range(M)], dtype=torch.float64,  # noqa
                                 device=device)[:, None]
    eta = rep(ETA0)
    for _ in range(20):  # a condition whose Q_uu is not PD at the planted triple: raise its eta
        st, _ = evaluate_multipliers(*prob, eta, rep(OMEGA0), rep(NU0))
        if bool(st["ok"].all()):
            break
        eta = torch.where(st["ok"], eta, 2 * eta)
    else:
        raise RuntimeError("bench problem: Q_uu not positive definite at the planted multipliers")
    return prob, st["kl_prior"][:, 0], st["kl_good"][:, 0], st["kl_bad"][:, 0]


def _loop_dual_calls(iterations: int, device: str, task: str) -> list:
    """Every `dualist_update` call (args, kwargs) of the first `iterations` iterations of a real
    D-MDGPS run (seed 0, the default settings), in order, as the loop made them."""
    import dgps.algo.mdgps as mdgps
    from dgps.algo.components import build
    from dgps.config import compose
    from dgps.policy.network import make_optimizer
    from dgps.run.callbacks import PhaseTimer

    cfg = compose([f"task={task}", "algo=dmdgps", f"device={device}", "progress=false", "record=false"])
    comp = build(cfg)
    opt = make_optimizer(comp.policy, lr=cfg.task.policy.lr)
    gen = torch.Generator().manual_seed(0)
    st = mdgps.initial_state(comp)
    calls = []
    real = mdgps.dualist_update

    def spy(*args, **kw):
        calls.append((args, dict(kw)))
        return real(*args, **kw)

    mdgps.dualist_update = spy
    try:
        for _ in range(iterations):
            st, _ = mdgps.iteration(comp, st, opt, gen, PhaseTimer())
    finally:
        mdgps.dualist_update = real
    return calls


def loop_problem(iterations: int = 3, device: str = "cpu", task: str = "planar3"):
    """The last dual solve's inputs by iteration `iterations` of a real D-MDGPS run (seed 0,
    default settings): ((dynamics, cost, prior, good, bad), eps, chi, xi, eta_init, options); the
    loop's warm pair (omega_init, nu_init) is left out of options, see `loop_table`."""
    args, kw = _loop_dual_calls(iterations, device, task)[-1]
    eps, chi, xi, eta_init = kw.pop("eps"), kw.pop("chi"), kw.pop("xi"), kw.pop("eta_init")
    kw.pop("backend", None)  # the loop's (cfg.accel.sweep): the tables choose their own
    warm = {n: kw.pop(n) for n in ("omega_init", "nu_init") if n in kw}
    return args, eps, chi, xi, eta_init, dict(kw, _warm=warm)


def loop_calls(iterations: int = 8, device: str = "cpu", task: str = "planar3") -> list:
    """Every dualist solve (with g or b) of the first `iterations` iterations of a real D-MDGPS run
    (seed 0, the default bounds): a list of (args, kwargs) as the loop passed them, `search` left out."""
    return [(args, {k: v for k, v in kw.items() if k != "search"})
            for args, kw in _loop_dual_calls(iterations, device, task)
            if len(args) > 3 and (args[3] is not None or args[4] is not None)]


def _violation(kp, kg, kb, eps, chi, xi):
    """Worst relative violation over conditions: max(KLp/eps - 1, KLg/chi - 1, 1 - KLb/xi)."""
    v = [max(kp[i] / eps[i] - 1, kg[i] / chi[i] - 1, 1 - kb[i] / xi[i]) for i in range(len(kp))]
    return max(v)


def _timed(fn, repeats):
    times, res = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), res


def search_table(dev: str, iterations: int) -> None:
    """Step 2's two searches (algo.dual_search) on the dual solves of a real planar3 D-MDGPS run."""
    calls = loop_calls(iterations, dev)
    print(f"\n# step 2's search, newton against zoom, on the {len(calls)} dualist solves of iterations "
          f"1-{iterations} of a planar3 D-MDGPS run (seed 0, default bounds, the loop's own arguments)")
    print(f"{'iteration':>9s} {'zoom s':>8s} {'newton s':>9s} {'sweeps z/n':>11s} {'passes z/n':>12s} "
          f"{'feasible z/n':>13s} {'cost newton/zoom':>17s}")
    tot = {"zoom": [0.0, 0, 0, 0], "newton": [0.0, 0, 0, 0]}
    ratios = []
    for i, (args, kw) in enumerate(calls):
        res = {}
        for search in ("zoom", "newton"):
            f = lambda: dualist_update(*args, **kw, search=search)  # noqa: E731
            t, r = _timed(f, 1)
            res[search] = (t, r)
            x = tot[search]
            x[0] += t
            x[1] += r.n_passes
            x[2] += r.n_candidates
            x[3] += int(r.feasible.sum())
        (tz, z), (tn, n) = res["zoom"], res["newton"]
        rel = (n.expected_cost - z.expected_cost).abs().max() / z.expected_cost.abs().max()
        ratios.append(tz / tn)
        print(f"{i + 1:9d} {tz:8.3f} {tn:9.3f} {z.n_passes:5d}/{n.n_passes:<5d} {z.n_candidates:6d}/"
              f"{n.n_candidates:<5d} {int(z.feasible.sum()):6d}/{int(n.feasible.sum()):<6d} "
              f"{float(rel):17.4f}")
    (tz, sz, cz, fz), (tn, sn, cn, fn) = tot["zoom"], tot["newton"]
    print(f"{'total':>9s} {tz:8.3f} {tn:9.3f} {sz:5d}/{sn:<5d} {cz:6d}/{cn:<5d} {fz:6d}/{fn:<6d}")
    print(f"# zoom / newton wall time: total {tz / tn:.2f}x, median per solve "
          f"{sorted(ratios)[len(ratios) // 2]:.2f}x; cost newton/zoom: the largest relative "
          "difference of the conditions' expected costs (both within kl_tol of the same bounds)")


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m bench.lqg", description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sizes", default="4,64,1024")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads (1: the small batched ops gain nothing from more)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--ref-repeats", type=int, default=3)
    ap.add_argument("--skip-reference", action="store_true")
    ap.add_argument("--skip-loop", action="store_true",
                    help="skip the table on the inputs of a real D-MDGPS iteration")
    ap.add_argument("--search-iterations", type=int, default=8,
                    help="iterations of the D-MDGPS run whose dual solves the newton / zoom table replays "
                         "(0: skip the table)")
    ap.add_argument("--max-candidates", type=int, default=4096,
                    help="memory bound of one chunk of a sweep (raise it on a large GPU)")
    a, _ = ap.parse_known_args(argv)  # tolerate options meant for other benches of `python -m bench`
    if a.device.startswith("cuda") and not torch.cuda.is_available():
        print("(skipped: CUDA not available)")
        return 0
    torch.set_num_threads(a.threads)
    dev = a.device
    name = torch.cuda.get_device_name() if dev.startswith("cuda") else "cpu"
    print(f"# bench.lqg  torch {torch.__version__}  device {dev} ({name})  threads "
          f"{torch.get_num_threads()}  float64")
    prob, eps, chi, xi = make_problem(4, dev)
    el = lambda t: [float(v) for v in t]  # noqa: E731
    E, Cc, X = el(eps), el(chi), el(xi)
    print(f"# planar size M=4 T=500 dX=12 dU=3; bounds eps={[round(v, 2) for v in E]} "
          f"chi={[round(v, 2) for v in Cc]} xi={[round(v, 2) for v in X]}")
    rows = []
    rb = None
    for backend in ("warp", "torch"):
        fn = lambda: dualist_update(*prob, eps=eps, chi=chi, xi=xi, backend=backend)  # noqa: E731
        fn()  # warm-up (allocator, CUDA context, kernel compile)
        tb_, rb_ = _timed(fn, a.repeats)
        rows.append((f"batched, {backend} sweep", tb_, rb_.n_passes, rb_.n_candidates,
                     el(rb_.kl_prior), el(rb_.kl_good), el(rb_.kl_bad)))
        if rb is None:
            tb, rb = tb_, rb_
    refs = {}
    if not a.skip_reference:
        for backend in ("torch", "warp"):
            tr_, rr_ = _timed(lambda: reference_update(prob, eps, chi, xi, backend=backend),
                              a.ref_repeats)
            refs[backend] = (tr_, rr_)
            rows.append((f"reference, {backend} sweep", tr_, sum(rr_["passes"]),
                         sum(rr_["passes"]), rr_["kl_prior"], rr_["kl_good"], rr_["kl_bad"]))
    print(f"{'method':37s} {'wall s':>8s} {'sweeps':>7s} {'passes':>7s} {'max viol':>9s}  "
          f"KLp/eps  KLg/chi  KLb/xi (per condition)")
    for nm, t, n, nc, kp, kg, kb in rows:
        ratios = " ".join(f"({kp[i] / E[i]:.3f},{kg[i] / Cc[i]:.3f},{kb[i] / X[i]:.3f})"
                          for i in range(4))
        print(f"{nm:37s} {t:8.3f} {n:7d} {nc:7d} {_violation(kp, kg, kb, E, Cc, X):9.4f}  "
              f"{ratios}")
    print("# sweeps: sequential batched sweeps; passes: LQG passes (candidates) in all sweeps")
    print(f"# batched multipliers eta={[round(v, 3) for v in el(rb.eta)]} "
          f"omega={[round(v, 4) for v in el(rb.omega)]} nu={[round(v, 3) for v in el(rb.nu)]} "
          f"feasible={rb.feasible.tolist()}")
    if refs:
        tr, rr = refs["torch"]
        print(f"# reference passes per condition {rr['passes']}; eta="
              f"{[round(v, 3) for v in rr['eta']]} omega={[round(v, 4) for v in rr['omega']]} "
              f"nu={[round(v, 3) for v in rr['nu']]}")
        print(f"# speed ratio, original scheme (reference on the torch sweep) / batched on the warp "
              f"sweep: {tr / tb:.1f}x")
        print(f"# speed ratio, same sweep code (both warp): {refs['warp'][0] / tb:.1f}x; "
              f"(both torch): {tr / rows[1][1]:.1f}x")
    if not a.skip_loop:
        loop_table(dev, a.skip_reference)
    if a.search_iterations > 0:
        search_table(dev, a.search_iterations)
    print("\n# scaling of the batched dualist_update over M (same generator, bounds from the "
          f"planted multipliers; chunks of <= {a.max_candidates} candidates)")
    print(f"{'M':>6s} {'wall s':>8s} {'passes':>7s} {'s / cond':>9s} {'feasible':>9s} "
          f"{'max viol':>9s}")
    for M in [int(s) for s in a.sizes.split(",") if s]:
        p, e, c, x = make_problem(M, dev)
        t, r = _timed(lambda: dualist_update(*p, eps=e, chi=c, xi=x,
                                            max_candidates=a.max_candidates), 1)
        # (default backend: the fused warp sweep where available)
        v = _violation(el(r.kl_prior), el(r.kl_good), el(r.kl_bad), el(e), el(c), el(x))
        print(f"{M:6d} {t:8.3f} {r.n_passes:7d} {t / M:9.4f} {int(r.feasible.sum()):5d}/{M:<3d} "
              f"{v:9.4f}")
    return 0


def loop_table(dev: str, skip_reference: bool) -> None:
    """Both methods on the dual solve's inputs of iteration 3 of a real planar3 D-MDGPS run."""
    prob, eps, chi, xi, eta_init, kw = loop_problem(3, dev)
    warm = kw.pop("_warm")
    el = lambda t: [float(v) for v in t]  # noqa: E731
    E, Cc, X = el(eps), el(chi), el(xi)
    print(f"\n# inputs of a real D-MDGPS iteration (planar3, seed 0, iteration 3; eps={[round(v, 1) for v in E]}"
          f" chi={Cc[0]:.0f} xi={X[0]:.0f}, warm start eta={[round(v, 1) for v in el(eta_init)]})")
    print(f"{'method':37s} {'wall s':>8s} {'sweeps':>7s} {'passes':>7s}  KLp/eps  KLg/chi  KLb/xi  "
          f"(omega, nu) per condition")
    rows = []
    # the first rows search (omega, nu) cold, as the reference does; the last starts at the
    # loop's warm pair (last iteration's omega, nu: algo.warm_multipliers)
    for backend, extra in (("warp", {}), ("torch", {}), ("warp", warm)):
        f = lambda: dualist_update(*prob, eps=eps, chi=chi, xi=xi, eta_init=eta_init,  # noqa: E731
                                   backend=backend, **kw, **extra)
        f()
        t, r = _timed(f, 3)
        rows.append((f"batched, {backend} sweep" + (", warm pair" if extra else ""), t, r.n_passes,
                     r.n_candidates, el(r.kl_prior), el(r.kl_good), el(r.kl_bad), el(r.omega), el(r.nu)))
    if not skip_reference:
        for backend in ("torch", "warp"):
            t, rr = _timed(lambda: reference_update(prob, eps, chi, xi, backend=backend), 1)
            rows.append((f"reference, {backend} sweep", t, sum(rr["passes"]), sum(rr["passes"]),
                         rr["kl_prior"], rr["kl_good"], rr["kl_bad"], rr["omega"], rr["nu"]))
    for nm, t, n, nc, kp, kg, kb, om, nu in rows:
        ratios = " ".join(f"({kp[i] / E[i]:.2f},{kg[i] / Cc[i]:.0f},{kb[i] / X[i]:.2f};"
                          f"{om[i]:.3g},{nu[i]:.3g})" for i in range(len(E)))
        print(f"{nm:37s} {t:8.3f} {n:7d} {nc:7d}  {ratios}")
    if not skip_reference:
        print(f"# speed ratio, original scheme (reference on the torch sweep) / batched on the warp "
              f"sweep: {rows[3][1] / rows[0][1]:.0f}x; same sweep code (both warp): "
              f"{rows[4][1] / rows[0][1]:.0f}x; with the warm pair: {rows[3][1] / rows[2][1]:.0f}x")
    print("# the loop's own arguments (default bounds: chi, xi relative to the plain MDGPS step, "
          "its eta handed on as plain_eta); the reference runs until its tolerance or 500 passes")


if __name__ == "__main__":
    main()
