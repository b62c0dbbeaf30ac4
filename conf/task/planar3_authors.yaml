# The authors' final planar scenario (their public iros2018 code), as faithfully as this project's
# physics allows: docs/authors_scenario.md gives every value below with its source (robolearn,
# scenarios/iros2018/, commits b22baeb / 1e44806). `dmdgps.yaml` below is
# scenarios/iros2018/hyperparameters/dmdgps.yaml (b22baeb), `scenario.py` scenarios/iros2018/scenario.py (1e44806).
# Known differences (no option for them here): the obstacle is cost-only (theirs is a free 0.5 kg
# body the arm can push), and their gripper and coupler inertias (docs/design.md 4.1).
name: planar3_authors
robot: planar3  # authors: pusher3dof.urdf (8b4c3b0); joint spacing, masses, damping, limits as planar3 (authors_scenario.md 2.6)
planar: null    # planar (x, y, yaw) features: authors' tgt0/tgt1 are (x, y, yaw) differences
dt: 0.03        # authors: scenario.py Ts 0.03 (Tend 15 / Ts = T 500)
substeps: 30    # authors: physics step 1 ms, frame_skip 30 (pusher3dof_env.py, bullet_env.py)
obstacle_radius: 0.05   # authors: target_cylinder.urdf r 0.05 (776596f)
obstacle_height: 0.1    # authors: target_cylinder.urdf height 0.1 (cost only here: the planar cost never sees the height)
noise_smooth_sigma: 5.0 # authors: scenario.py smooth_noise_var 5, passed as the Gaussian filter's sigma (agent_utils.py generate_noise)
noise_var_scale: 0.1    # authors: scenario.py noise_var_scale 0.1 (l. 664): samples explore with 0.1 C_t
noise_renormalize: true # authors: scenario.py smooth_noise_renormalize True (l. 663); agent_utils.py generate_noise (b22baeb l. 38-51): n sqrt(0.1) / std_t(n) per trajectory and dimension (numpy var, ddof 0)
# authors: pybullet's ee yaw in (-pi, pi], the difference to the target not wrapped (pusher3dof_env.py
# l. 259-274). Neither option is exactly that; unwrapped (yaw0 + a.q) equals it while the ee yaw stays
# in (-pi, pi] (every condition's start and target), wrapped would also wrap the difference
yaw: unwrapped
rotation: log           # spatial tasks' rotation features (unused by planar ones)
sample_action: commanded  # authors: agent.py records the commanded, unclipped action
# authors: dmdgps.yaml init_cond (l. 23-28), train_cond [0, 1, 2, 3], test_cond [0, 1, 2, 3, 4]
# (the test rollouts include the training conditions; here test holds condition 4 only, the runner
# evaluates train and test); the same rows as conf/task/planar3.yaml
train:
  - {q0: [-90.0, 20.0, 2.0], target: [0.369, 0.651, 83.9], obstacle: [0.655, -0.058]}
  - {q0: [-90.0, 20.0, 2.0], target: [0.391, 0.655, 81.4], obstacle: [0.696, -0.062]}
  - {q0: [-90.0, 20.0, 2.0], target: [0.330, 0.686, 85.3], obstacle: [0.693, -0.093]}
  - {q0: [-90.0, 20.0, 2.0], target: [0.643, 0.449, 51.5], obstacle: [0.678, -0.013]}
test:
  - {q0: [-90.0, 20.0, 2.0], target: [0.199, 0.717, 97.9], obstacle: [0.678, -0.088]}
cost:
  # the target term: the authors' evall1l2term (cost_utils.py l. 32-89) on g = ee - target (x, y, yaw)
  # (CostState on tgt0, scenario.py l. 253-289):
  #   weight_t [0.5 l2 sum_k wp_k g_k^2 + l1 sqrt(alpha + sum_k (wp_k g_k)^2)], weight_t = 1 (+ 1e3 at T-1)
  target_kind: l1l2
  l1: 10.0                      # authors: dmdgps.yaml l1_l2[0] (l. 62-65)
  l2: 0.05                      # authors: dmdgps.yaml l1_l2[1]
  l1l2_alpha: 1.0e-10           # authors: scenario.py alpha 1e-10 (l. 261, 279), inside the root, unscaled
  l1l2_weights: [10.0, 10.0, 0.1]  # authors: dmdgps.yaml state_diff_weights wp (l. 56-60), x, y, yaw
  l1l2_stage_weight: 1.0        # authors: dmdgps.yaml cost_weights[1] (l. 50-54), RAMP_CONSTANT: every t, T-1 included
  l1l2_final_weight: 1.0e3      # authors: dmdgps.yaml cost_weights[2], RAMP_FINAL_ONLY: T-1 (and l1 sqrt(alpha) at t < T-1)
  # target_kind rho's nearest eq.-14 form (authors_scenario.md 2.1; unused with l1l2): exact in
  # position and in the root (yaw 1e-4 there); the quadratic's yaw weight is 1e-4 x 0.25, theirs 0.0025
  kind: sqrt
  w1: 1.001e5                   # 1001 x 100 (stage + final at T-1)
  w2: 250.25                    # 1001 x 0.25
  w4: 100.0                     # l1 x wp_x = 10 x 10
  w5: 0.25                      # 0.5 l2 wp_x
  gamma1: 1.0e-12               # alpha / wp_x^2
  gamma2: 1.0e-12
  g_weights: [1.0, 1.0, 1.0e-4] # (wp_yaw / wp_x)^2
  curvature: auto               # l1l2: the exact Hessian (authors' evall1l2term's; convex, so PSD)
  # the safe-distance term: the authors' CostSafeDistance (cost_safe_distance.py l. 46-65) on tgt1 = ee -
  # obstacle centre, x and y (idx_to_use [0, 1]): per-axis linear hinge sum_i slope max(0, s - |o_i|)
  safe_kind: per_axis
  per_axis_distance: 0.10606601717798213  # authors: scenario.py safe_distance sqrt(safe_radius^2 / 2), safe_radius 0.15
  per_axis_slope: 1.0           # authors: dmdgps.yaml inside_cost 1 (l. 67); outside_cost 0
  w6: 2.0e3                     # authors: dmdgps.yaml cost_weights[3] (stage safe, RAMP_CONSTANT)
  w3: 2.002e6                   # safe weight at T-1: authors' cost_weights[4] 2e6 (final, RAMP_FINAL_ONLY) + the stage 2e3
  # authors' quirk (authors_scenario.md 2.2): the ramp multiplies only the gradient, so the value of the
  # final term is added at every step: each step's value is w3 h_t = (2e3 + 2e6) h_t, its gradient w6 (w3 at T-1)
  safe_value_every_step: true
  d_safe: 0.15                  # signed_distance kind's margin (unused by per_axis); authors: safe_radius 0.15
  hinge_length: null            # signed_distance kind only
  distance: analytic            # signed distance (metrics' contacts; the signed_distance kind)
  w7: 5.0e-7                    # authors: CostAction 0.5 |u|^2 (cost_action.py, wu 1) x cost_weights[0] 1e-6
  w7_final: 5.0e-7              # authors: CostAction has no ramp, so it acts at T-1 too
policy:
  hidden: [40, 40]      # authors: dmdgps.yaml dim_hidden, 2 x 40 ReLU (tf_models.py)
  iterations: 5000      # authors: scenario.py tf_iterations 5000 per S-step
  batch_size: 64        # authors: scenario.py batch_size 64
  lr: 1.0e-5            # authors: scenario.py lr 1e-5
  min_var: 0.0          # authors: no floor on the network's variance (ours: the option)
  precision_clip: 0.0   # authors: precision-weighted loss, uncapped
  # authors: scenario.py weight_decay 0.005 (l. 158), tf_utils.py TfSolver (b22baeb l. 88-107): + 0.005 tf.nn.l2_loss(v) = 0.005 sum v^2 / 2
  # over all trainable variables, on a loss sum_s d'Pd / (2 B) (tf_models.py euclidean_loss_layer l. 38-55).
  # Ours is eq. 13's mean_s d'Pd, twice theirs: the same Adam updates need weight_decay 2 x 0.005
  weight_decay: 0.01
init:
  setpoint: authors     # authors: lin_gauss_init.py init_pd (b22baeb l. 120-165; scenario.py l. 549-559, state_to_pd joints): k = 2 K x0 (l. 158), set point -2 q0, no gravity hold
  kp: 0.01              # authors: scenario.py init_pd pos_gains 0.01
  kd: 1.0e-4            # authors: vel_gains_mult 0.01 x pos_gains 0.01
  variance: 1.0         # authors: scenario.py init_var 1.0 per joint (0.5 was the older reacher_gps scenario's)
