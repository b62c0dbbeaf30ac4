# @package _global_
# The paper's stated settings (and this project's earlier literal reading of them), every
# departure of the defaults undone: `python -m dgps.train preset=paper`. RESULTS.md lists what
# each departure changes and the evidence for it.
# Task-specific values: conf/preset_task/paper_<task>.yaml.
task:
  yaw: wrapped              # atan2 yaw, cut at +-pi (the default: continuous in q)
  sample_action: commanded  # samples record the commanded torque (the default: the applied one)
  cost:
    g_weights: null         # |g|^2 with unit weights (the default for planar3: yaw weight 0.36)
  init:
    variance: 1.0           # the paper's initial controller variance
  rotation: log             # rotation vectors (the default for arm7: the entries of R - I)
  policy:
    precision_clip: 0.0     # eq. 13 weights uncapped (the default for arm7: 2 x the median)
algo:
  pbar_method: regression   # pbar by regression on the samples (the default: the network's Jacobian)
  clip_targets: false       # supervised targets as the local controller's mean, unclipped
  base_kl_step: 0.1         # eps per step (the authors' value)
  # the authors' bound values held fixed (conf/bounds/authors.yaml), whatever bounds= says; their
  # rescaling every iteration is bounds=authors_scaled / preset=authors
  dualist_bounds: fixed
  good_bad_model: open_loop
  good_bad_cov: 0.03
  chi: 0.4
  xi: 60.0
  max_omega: 0.1
  max_nu: 2.0
  kl_tol: 0.1               # the solver's tolerance (bounds=mild: 0.02)
dynamics:
  fit_state: full           # regress the whole task state (the default: [q, qd], task rows by the kinematics)
