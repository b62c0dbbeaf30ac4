task:
  name: arm7
  robot: arm7
  planar: null
  dt: 0.03
  substeps: 30
  obstacle_radius: 0.06
  obstacle_height: 0.6
  train:
  - q0:
    - 20.0
    - 50.0
    - 35.0
    - 75.0
    - 0.0
    - 0.0
    - 0.0
    target:
    - 0.525
    - 0.187
    - -0.136
    - 106.0
    - 3.0
    - -63.1
    obstacle:
    - 0.475
    - 0.008
    - -0.213
  - q0:
    - 20.0
    - 50.0
    - 35.0
    - 75.0
    - 0.0
    - 0.0
    - 0.0
    target:
    - 0.318
    - 0.155
    - 0.112
    - -171.0
    - -17.8
    - -149.1
    obstacle:
    - 0.372
    - -0.008
    - -0.089
  - q0:
    - 20.0
    - 50.0
    - 35.0
    - 75.0
    - 0.0
    - 0.0
    - 0.0
    target:
    - 0.64
    - 0.052
    - 0.107
    - 146.6
    - -45.1
    - -153.5
    obstacle:
    - 0.533
    - -0.059
    - -0.091
  - q0:
    - 20.0
    - 50.0
    - 35.0
    - 75.0
    - 0.0
    - 0.0
    - 0.0
    target:
    - 0.304
    - 0.345
    - -0.196
    - -174.8
    - -71.1
    - -112.2
    obstacle:
    - 0.365
    - 0.088
    - -0.243
  test:
  - q0:
    - 20.0
    - 50.0
    - 35.0
    - 75.0
    - 0.0
    - 0.0
    - 0.0
    target:
    - 0.384
    - 0.285
    - -0.032
    - -118.2
    - 15.4
    - 126.3
    obstacle:
    - 0.405
    - 0.058
    - -0.161
  cost:
    kind: lorentzian
    w1: 300.0
    w2: 300.0
    w3: 500.0
    w4: 30.0
    w5: 30.0
    w6: 50.0
    w7: 0.1
    gamma1: 1.0e-05
    gamma2: 1.0e-05
    d_safe: 0.217
    w7_final: 0.0
    g_weights: null
    hinge_length: null
    curvature: auto
    distance: analytic
  policy:
    hidden:
    - 64
    - 64
    iterations: 5000
    batch_size: 128
    lr: 0.001
    min_var: 0.0
    precision_clip: 2.0
  init:
    kp: 5.0
    kd: 1.0
    variance: 1.0
  noise_smooth_sigma: 2.0
  yaw: unwrapped
  rotation: matrix
  sample_action: applied
algo:
  name: dmdgps
  use_good: true
  use_bad: true
  drop_worst: 0
  base_kl_step: 1.0
  chi: 0.4
  xi: 60.0
  max_omega: 0.1
  max_nu: 2.0
  n_good: 1
  n_bad: 1
  good_bad_cov: 0.03
  good_bad_model: open_loop
  dualist_bounds: fixed
  chi_rel: 0.85
  xi_rel: 1.15
  adapt_factor: 1.5
  init_step_mult: 1.0
  min_step_mult: 0.5
  max_step_mult: 3.0
  pbar_method: jacobian
  dual_fallback: cap
  warm_multipliers: true
  kl_reference: pbar
  train_policy: true
  sample_from: local
  clip_targets: true
  kl_tol: 0.1
dynamics:
  kind: fitted
  n_clusters: 20
  max_buffer_samples: 20
  em_iters: 100
  prior_strength: 1.0
  cov_floor: 1.0e-06
  analytic_task_rows: full
  fit_state: joint
  numdiff_eps: 1.0e-06
accel:
  name: cpu
  sweep: warp
  expected_cost: warp
  rollouts: kernels
  supervised: packed
seed: 3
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
