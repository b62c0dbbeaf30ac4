# The project's 7-DoF anthropomorphic arm (robots/urdf/arm7.urdf), the paper's second experiment.
# Conditions designed against the URDF (dgps/task/reaching.py documents how); angles in degrees.
# Note: the initial hand is already within d_safe = 0.217 m of each obstacle (hinge active at t = 0).
name: arm7
robot: arm7     # a robot of robots/urdf/ by name, or a path to a .urdf file
planar: null    # planar (x, y, yaw) or spatial task features; null: from the robot (planar when every joint axis is along z)
dt: 0.03
substeps: 30
obstacle_radius: 0.06
obstacle_height: 0.6
noise_smooth_sigma: 2.0
noise_var_scale: 1.0        # exploration noise variance (ours: the local covariance as it is; the authors' 0.1: task=planar3_authors)
noise_renormalize: false    # true: each trajectory rescaled to empirical variance noise_var_scale (the authors' generate_noise)
yaw: unwrapped          # planar tasks' yaw features (unused by arm7's spatial ones)
# rotation features: matrix (the entries of R_t' R - I and R - I, continuous) or log (rotation
# vectors, cut at angle pi; preset=paper). Condition 0 starts 150 deg from its target, and its
# samples cross the cut: matrix features (and precision_clip below) let MDGPS reach the targets
# where log features do not (RESULTS.md, "The 7-DoF arm")
rotation: matrix
sample_action: applied  # samples record the torque the simulator applied (clipped), not the command
train:
  - {q0: [20.0, 50.0, 35.0, 75.0, 0.0, 0.0, 0.0], target: [0.525, 0.187, -0.136, 106.0, 3.0, -63.1], obstacle: [0.475, 0.008, -0.213]}
  - {q0: [20.0, 50.0, 35.0, 75.0, 0.0, 0.0, 0.0], target: [0.318, 0.155, 0.112, -171.0, -17.8, -149.1], obstacle: [0.372, -0.008, -0.089]}
  - {q0: [20.0, 50.0, 35.0, 75.0, 0.0, 0.0, 0.0], target: [0.64, 0.052, 0.107, 146.6, -45.1, -153.5], obstacle: [0.533, -0.059, -0.091]}
  - {q0: [20.0, 50.0, 35.0, 75.0, 0.0, 0.0, 0.0], target: [0.304, 0.345, -0.196, -174.8, -71.1, -112.2], obstacle: [0.365, 0.088, -0.243]}
test:
  - {q0: [20.0, 50.0, 35.0, 75.0, 0.0, 0.0, 0.0], target: [0.384, 0.285, -0.032, -118.2, 15.4, 126.3], obstacle: [0.405, 0.058, -0.161]}
cost:
  kind: lorentzian
  w1: 300.0
  w2: 300.0
  w3: 500.0
  w4: 30.0
  w5: 30.0
  w6: 50.0
  w7: 0.1
  gamma1: 1.0e-5
  gamma2: 1.0e-5
  d_safe: 0.217
  w7_final: 0.0
  g_weights: null
  hinge_length: null
  curvature: auto
  distance: analytic
  # the authors' target and safe-distance terms (task=planar3_authors), off here: eq. 14 as above
  target_kind: rho      # rho (eq. 14 with kind, w1/w2/w4/w5, gamma, g_weights) or l1l2 (the authors' evall1l2term; unused fields below otherwise)
  l1: 10.0              # l1l2 root weight (authors: dmdgps.yaml l1_l2[0])
  l2: 0.05              # l1l2 quadratic weight (authors: dmdgps.yaml l1_l2[1])
  l1l2_alpha: 1.0e-10   # inside the l1l2 root (authors: scenario.py alpha)
  l1l2_weights: null    # l1l2 wp per g component (null: all 1; authors' planar [10, 10, 0.1]: dmdgps.yaml state_diff_weights)
  l1l2_stage_weight: 1.0    # l1l2 weight at every step (authors: dmdgps.yaml cost_weights[1])
  l1l2_final_weight: 1.0e3  # l1l2 weight added at T-1 (authors: dmdgps.yaml cost_weights[2])
  safe_kind: signed_distance   # signed_distance (hinge on the distance to the surface, d_safe) or per_axis (the authors' hinge about the centre)
  per_axis_distance: 0.10606601717798213  # per_axis band half-width (authors: scenario.py sqrt(safe_radius^2 / 2), safe_radius 0.15)
  per_axis_slope: 1.0   # per_axis slope (authors: dmdgps.yaml inside_cost)
  safe_value_every_step: false  # true: the authors' quirk, every step's safe value weighted w3 (gradient w6, w3 at T-1)
policy:
  hidden: [64, 64]
  iterations: 5000
  batch_size: 128
  lr: 1.0e-3
  min_var: 0.0   # floor on the network's action variances (dgps/policy/network.py closed_form_covariance); 0: none
  # cap on a sample's eq. 13 weight, times the median precision trace (dgps/policy/network.py
  # clip_precision); 0: none (preset=paper). The Lorentzian's curvature near the target shrinks
  # the late steps' covariances; uncapped, their weights drive the late divergence of the
  # supervised loss (RESULTS.md, "The 7-DoF arm")
  precision_clip: 2.0
  weight_decay: 0.0     # L2 weight_decay * sum w^2 / 2 on all parameters in the supervised step (ours: none)
init:
  setpoint: q0       # ours: PD toward q0 plus the gravity torque at q0 (the authors' init_pd: authors)
  kp: 5.0
  kd: 1.0
  variance: 1.0
