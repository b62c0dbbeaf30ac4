# Main config: D-MDGPS on the planar arm with dynamics fitted from samples.
# Schema and ranges: dgps/config.py. Override anything on the command line, e.g.
#   python -m dgps.train algo=mdgps seed=3 iterations=20 horizon=200
# `_self_` comes first so that the group files (task/, algo/, dynamics/) override the shared
# defaults below; the command line overrides everything.
defaults:
  - _self_
  - task: planar3
  - algo: dmdgps
  - dynamics: fitted
  # the dualist bounds chi and xi and the good/bad fits (conf/bounds/; dgps/algo/dualist_bounds.py):
  # mild relative bounds that act (the authors' chi and xi held fixed, bounds=authors or preset=paper,
  # barely act; the authors' own scheme rescales them every iteration: bounds=authors_scaled, preset=authors)
  - bounds: mild
  # which implementation of each accelerated piece runs (conf/accel/, dgps/run/accel.py): none (the
  # torch references end to end), cpu (the accelerated ones, today's numbers) or gpu (on device=cuda)
  - accel: cpu
  # last, so that it overrides the groups above: `preset=paper` restores the paper's settings
  - preset: default
  # and the task-specific part of the preset, where there is one (conf/preset_task/<preset>_<task>.yaml)
  - optional preset_task: ${preset}_${task}

seed: 0
iterations: 50
samples: 6        # per condition per iteration
horizon: 500      # T (15 s at dt = 0.03)
device: cpu
record: true      # write rollouts.rrd
spawn_viewer: false
record_stride: 5
figures: true
progress: true
checkpoint_every: 1
threads: 1         # torch CPU threads (small batched ops run best on one)
pipeline: true     # CPU: sample + fit dynamics of iteration k+1 in a thread beside k's supervised step (same numbers)
supervised_worker: true  # with the pipeline: the supervised step's Adam loop in a child process (same numbers)
resume: null

# Shared by every algorithm variant (the authors' values); algo/*.yaml set what differs.
algo:
  drop_worst: 0
  base_kl_step: 1.0     # eps per time step (times T and the step multiplier); the authors': 0.1 (preset=paper)
  chi: 0.4              # KL(p || good) <= chi * T
  xi: 60.0              # KL(p || bad)  >= xi * T
  max_omega: 0.1
  max_nu: 2.0
  n_good: 1
  n_bad: 1
  good_bad_cov: 0.03
  init_step_mult: 1.0
  min_step_mult: 0.5
  max_step_mult: 3.0
  good_bad_model: open_loop # g and b: open_loop (the authors', covariance good_bad_cov I), samples, local_cov, local (p_i re-centred on the samples)
  dualist_bounds: fixed     # chi and xi: fixed (chi T, xi T every iteration: the authors' values, not their scheme), authors_scaled (the authors' rescaling every iteration), relative or adaptive (dgps/algo/dualist_bounds.py)
  chi_rel: 0.85             # relative/adaptive: KL(p_new || g) <= chi_rel KL(p_plain || g), p_plain the MDGPS step
  xi_rel: 1.15              # relative/adaptive: KL(p_new || b) >= xi_rel KL(p_plain || b)
  adapt_factor: 1.5         # adaptive: each update's gap change
  pbar_method: jacobian   # pbar from the network's Jacobian at the samples; regression on the samples (the authors' code; the paper does not say): preset=paper
  dual_fallback: cap   # infeasible bounds: best dual within the caps (cap) or drop xi, then chi (relax)
  warm_multipliers: true   # dual solve tries last iteration's (omega, nu) first, kept only if KKT-certified
  kl_reference: pbar       # trust-region centre: pbar (MDGPS) or previous (the last local controller: trajopt)
  train_policy: true       # step 9; algo=trajopt has no global policy
  sample_from: local       # step 3's samples: the local controllers (Algorithm 1) or the global policy (global: on-policy MDGPS)
  clip_targets: true       # supervised targets clipped to the torque limits (the simulator applies no more)
  kl_tol: 0.1              # the dual solver's relative tolerance on eps, chi and xi (dgps/lqg/dual.py)
  # who weighs g and b in the augmented cost: paper (omega -log g, -nu -log b; ours, the paper's
  # eq. 6-12) or authors (nu -log g, -omega -log b: authors' robolearn/utils/traj_opt/dualist_traj_opt.py
  # backward calls compute_traj_cost(m, eta, nu, omega) against robolearn/algos/gps/dual_gps.py's
  # signature (cond, eta, omega, nu), 29f206b; docs/authors_scenario.md 2.5)
  multiplier_order: paper
  # g and b: the samples of lowest / highest total cost (cost; authors: scenarios/iros2018/hyperparameters/
  # dmdgps.yaml l. 90 bad_costs [], b22baeb) or safe-distance cost (safety: its commented [3, 4], with
  # robolearn/algos/dualism.py's fallback to the total where it is 0; docs/authors_scenario.md 2.4)
  rank_by: cost
  # step 8's solver: batched (ours, dgps/lqg/dual.py) or reference (the authors' DualistTrajOpt.update:
  # eta bracketing then projected Adam, alpha 0.5, 500 passes; scenarios/iros2018/scenario.py l. 590-591
  # adam_alpha, adam_max_iter, 1e44806; dgps/lqg/dual_reference.py authors_update)
  dual_solver: batched
  # the batched solver's search over (omega, nu): newton (ours: Newton steps on the dual's KKT conditions
  # in (log D, omega, nu), 3-10 sweeps, the zoom for any condition they leave uncertified) or zoom (ours:
  # the 3 x 3 grid halved each round, 20-55 sweeps); both end certified to kl_tol (dgps/lqg/dual.py;
  # docs/performance.md, change 33: 5.2x fewer seconds on a replay of planar3 solves, learning unchanged)
  dual_search: newton
  # authors_scaled: xi's multiplier clipped to [min_bad_mult, max_bad_mult] after clip(J(b)/J(p), 0.1, 10)
  # (authors: scenarios/iros2018/scenario.py l. 623-624 min_bad_mult / max_bad_mult, 1e44806; applied in
  # robolearn/algos/dualism.py l. 370-371, 29f206b)
  min_bad_mult: 0.1
  max_bad_mult: 3.0
  # extra metrics.csv columns for the paper's iteration-3 mechanism (ours: b's safe share, contact,
  # least-safe rank, the authors' per-axis hinge; dgps/algo/metrics.py); off keeps existing runs' columns
  safety_metrics: false

dynamics:
  n_clusters: 20
  max_buffer_samples: 20   # trajectories per condition kept for the GMM prior
  em_iters: 100
  prior_strength: 1.0
  cov_floor: 1.0e-6
  analytic_task_rows: full   # analytic F task-space rows: full (d x'/d x) or delta (increments)
  fit_state: joint   # fitted: regress [q, qd], task rows by the kinematics (dgps/dynamics/joint_lift.py); the whole-state fit of the authors' code: full (preset=paper)
  numdiff_eps: 1.0e-6 # numdiff: central-difference step of q, qd, tau (float64; dgps/dynamics/central_differences.py)

hydra:
  run:
    dir: runs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${task.name}_${algo.name}_${dynamics.kind}_s${seed}
  sweep:
    dir: runs/multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${hydra.job.num}_${task.name}_${algo.name}_${dynamics.kind}_s${seed}
  job:
    chdir: false
  # the console keeps to warnings (the progress bar shows the metrics); train.log gets everything
  job_logging:
    handlers:
      console:
        level: WARNING
