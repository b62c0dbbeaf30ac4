task:
  name: planar3_authors
  robot: planar3
  planar: null
  dt: 0.03
  substeps: 30
  obstacle_radius: 0.05
  obstacle_height: 0.1
  train:
  - q0:
    - -90.0
    - 20.0
    - 2.0
    target:
    - 0.369
    - 0.651
    - 83.9
    obstacle:
    - 0.655
    - -0.058
  - q0:
    - -90.0
    - 20.0
    - 2.0
    target:
    - 0.391
    - 0.655
    - 81.4
    obstacle:
    - 0.696
    - -0.062
  - q0:
    - -90.0
    - 20.0
    - 2.0
    target:
    - 0.33
    - 0.686
    - 85.3
    obstacle:
    - 0.693
    - -0.093
  - q0:
    - -90.0
    - 20.0
    - 2.0
    target:
    - 0.643
    - 0.449
    - 51.5
    obstacle:
    - 0.678
    - -0.013
  test:
  - q0:
    - -90.0
    - 20.0
    - 2.0
    target:
    - 0.199
    - 0.717
    - 97.9
    obstacle:
    - 0.678
    - -0.088
  cost:
    kind: sqrt
    w1: 100100.0
    w2: 250.25
    w3: 2002000.0
    w4: 100.0
    w5: 0.25
    w6: 2000.0
    w7: 5.0e-07
    gamma1: 1.0e-12
    gamma2: 1.0e-12
    d_safe: 0.15
    w7_final: 5.0e-07
    g_weights:
    - 1.0
    - 1.0
    - 0.0001
    hinge_length: null
    curvature: auto
    distance: analytic
    target_kind: l1l2
    l1: 10.0
    l2: 0.05
    l1l2_alpha: 1.0e-10
    l1l2_weights:
    - 10.0
    - 10.0
    - 0.1
    l1l2_stage_weight: 1.0
    l1l2_final_weight: 1000.0
    safe_kind: per_axis
    per_axis_distance: 0.10606601717798213
    per_axis_slope: 1.0
    safe_value_every_step: true
  policy:
    hidden:
    - 40
    - 40
    iterations: 5000
    batch_size: 64
    lr: 1.0e-05
    min_var: 0.0
    precision_clip: 0.0
    weight_decay: 0.01
  init:
    setpoint: authors
    kp: 0.01
    kd: 0.0001
    variance: 1.0
  noise_smooth_sigma: 5.0
  noise_var_scale: 0.1
  noise_renormalize: true
  yaw: unwrapped
  rotation: log
  sample_action: commanded
algo:
  name: bmdgps
  use_good: false
  use_bad: true
  drop_worst: 0
  base_kl_step: 0.1
  chi: 0.4
  xi: 60.0
  max_omega: 0.1
  max_nu: 2.0
  n_good: 1
  n_bad: 1
  good_bad_cov: 0.03
  good_bad_model: open_loop
  dualist_bounds: authors_scaled
  chi_rel: 0.95
  xi_rel: 1.05
  adapt_factor: 1.5
  init_step_mult: 1.0
  min_step_mult: 0.5
  max_step_mult: 3.0
  pbar_method: regression
  dual_fallback: cap
  warm_multipliers: true
  kl_reference: pbar
  train_policy: true
  sample_from: local
  clip_targets: false
  kl_tol: 0.1
  multiplier_order: authors
  rank_by: cost
  dual_solver: batched
  min_bad_mult: 0.1
  max_bad_mult: 3.0
  safety_metrics: true
dynamics:
  kind: fitted
  n_clusters: 20
  max_buffer_samples: 20
  em_iters: 100
  prior_strength: 1.0
  cov_floor: 1.0e-06
  analytic_task_rows: full
  fit_state: full
  numdiff_eps: 1.0e-06
accel:
  name: cpu
  sweep: warp
  expected_cost: warp
  rollouts: kernels
  supervised: packed
seed: 25
iterations: 50
samples: 6
horizon: 500
device: cpu
record: false
spawn_viewer: false
record_stride: 5
figures: false
progress: false
checkpoint_every: 1
threads: 1
pipeline: false
supervised_worker: true
resume: null
