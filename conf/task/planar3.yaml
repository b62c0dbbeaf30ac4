# The paper's 3-DoF planar arm (docs/design.md section 4.1). Angles in degrees.
name: planar3
robot: planar3  # a robot of robots/urdf/ by name, or a path to a .urdf file
planar: null    # planar (x, y, yaw) or spatial task features; null: from the robot (planar when every joint axis is along z)
dt: 0.03
substeps: 30
obstacle_radius: 0.05
obstacle_height: 0.4
noise_smooth_sigma: 2.0
noise_var_scale: 1.0        # exploration noise variance (ours: the local covariance as it is; the authors' 0.1: task=planar3_authors)
noise_renormalize: false    # true: each trajectory rescaled to empirical variance noise_var_scale (the authors' generate_noise)
yaw: unwrapped          # EE yaw features continuous in q (wrapped: atan2, cut at +-pi)
rotation: log           # spatial tasks' rotation features (unused by planar ones)
sample_action: applied  # samples record the torque the simulator applied (clipped), not the command
train:
  - {q0: [-90.0, 20.0, 2.0], target: [0.369, 0.651, 83.9], obstacle: [0.655, -0.058]}
  - {q0: [-90.0, 20.0, 2.0], target: [0.391, 0.655, 81.4], obstacle: [0.696, -0.062]}
  - {q0: [-90.0, 20.0, 2.0], target: [0.330, 0.686, 85.3], obstacle: [0.693, -0.093]}
  - {q0: [-90.0, 20.0, 2.0], target: [0.643, 0.449, 51.5], obstacle: [0.678, -0.013]}
test:
  - {q0: [-90.0, 20.0, 2.0], target: [0.199, 0.717, 97.9], obstacle: [0.678, -0.088]}
cost:
  kind: sqrt
  w1: 1.0e4
  w2: 50.0
  w3: 2.0e6
  w4: 1000.0   # stage sqrt-distance weight: final/stage ratio w1/w4 = 10, as the paper's own arm7 cost (paper: 10, preset=paper; RESULTS.md)
  w5: 5.0e-2
  w6: 2.0e3
  w7: 1.0e-6
  gamma1: 1.0e-10
  gamma2: 1.0e-10
  d_safe: 0.15
  w7_final: 0.0
  g_weights: [1.0, 1.0, 0.36]  # |g|^2 weights (x, y, yaw): ours; 0.6 squared, the yaw weight of the authors' OLDER scenario (robolearn scenarios/dualist_gps/reacher_gps, 8f718b6), not of their iros2018 one (wp [10, 10, 0.1] inside the norm: task=planar3_authors); paper: null, all 1
  hinge_length: null    # hinge Gauss-Newton curvature length (null: d_safe)
  curvature: auto
  distance: analytic    # or fcl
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
  hidden: [40, 40]
  iterations: 5000
  batch_size: 128     # ours (the authors' iros2018 code: 64; task=planar3_authors)
  lr: 1.0e-3          # ours (the authors' iros2018 code: 1e-5; task=planar3_authors)
  min_var: 0.0   # floor on the network's action variances (dgps/policy/network.py closed_form_covariance); 0: none
  precision_clip: 0.0   # cap on a sample's eq. 13 weight, times the median precision trace (dgps/policy/network.py clip_precision); 0: none
  weight_decay: 0.0     # L2 weight_decay * sum w^2 / 2 on all parameters in the supervised step (ours: none; the authors' iros2018 code: 0.005, task=planar3_authors)
init:
  setpoint: q0       # ours: PD toward q0 plus the gravity torque at q0 (the authors' init_pd: authors)
  kp: 1.0
  kd: 0.3
  variance: 0.5      # ours, taken from the authors' OLDER reacher_gps scenario (8f718b6); their iros2018 scenario: 1.0 (task=planar3_authors); the paper gives none (preset=paper: 1.0)
