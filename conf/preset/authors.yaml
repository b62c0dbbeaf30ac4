# @package _global_
# The authors' public iros2018 algorithm settings (docs/authors_scenario.md, read from
# domingoesteban/robolearn), for `task=planar3_authors preset=authors algo=mdgps|bmdgps|dmdgps|gmdgps`:
# their step size, pbar, dynamics fit, good/bad fits and the bound rescaling every iteration.
# The task's own values (cost, noise, initial controller, supervised step) live in the task file.
# The multiplier swap of their solver stays off here (algo.multiplier_order=authors turns it on).
algo:
  base_kl_step: 0.1         # authors: scenarios/iros2018/hyperparameters/dmdgps.yaml l. 92 kl_step, b22baeb
  pbar_method: regression   # authors: robolearn/policies/policy_prior.py ConstantPolicyPrior (regression on the samples), 5fcff76
  clip_targets: false       # authors: supervised targets K x + k unclipped (policy_opt_tf.py, 29f206b)
  dualist_bounds: authors_scaled  # authors: robolearn/algos/dualism.py l. 286-373, rescaled from iteration 1 (29f206b)
  good_bad_model: open_loop       # authors: robolearn/utils/policy_utils.py fit_linear_gaussian_policy, 71b8071
  good_bad_cov: 0.03              # authors: scenario.py l. 635-636 min_good_var / min_bad_var, 1e44806
  chi: 0.4                        # authors: dmdgps.yaml l. 94 kl_good (per step), b22baeb
  xi: 60.0                        # authors: dmdgps.yaml l. 93 kl_bad (per step), b22baeb
  max_omega: 0.1                  # authors: dmdgps.yaml l. 97 max_omega, b22baeb
  max_nu: 2.0                     # authors: dmdgps.yaml l. 96 max_nu, b22baeb
  kl_tol: 0.1                     # authors: scenario.py l. 584-586 step_tol / bad_tol / good_tol, 1e44806
  min_bad_mult: 0.1               # authors: scenario.py l. 623 min_bad_mult, 1e44806
  max_bad_mult: 3.0               # authors: scenario.py l. 624 max_bad_mult, 1e44806
  safety_metrics: true            # ours: the iteration-3 mechanism's columns (dgps/algo/metrics.py)
dynamics:
  fit_state: full           # authors: DynamicsLRPrior regresses the whole 12-dim state (docs/authors_scenario.md 2.6)
