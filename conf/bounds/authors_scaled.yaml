# @package algo
# The authors' dualist bounds with their rescaling (docs/authors_scenario.md 2.4): chi = 0.4 and
# xi = 60 nats per step (authors: scenarios/iros2018/hyperparameters/dmdgps.yaml kl_good / kl_bad
# l. 93-94, b22baeb), times T, rescaled per condition from the second iteration on
# (robolearn/algos/gps/dual_gps.py l. 118-125, robolearn/algos/dualism.py l. 286-373, 29f206b):
# chi T clip(5 step_mult, 0.1, 10) and xi T clip(clip(J(b) / J(p), 0.1, 10), min_bad_mult,
# max_bad_mult); the first iteration keeps chi T and xi T (robolearn/algos/gps/gps_utils.py l. 50-51:
# multipliers 1). g and b open loop with covariance 0.03 I, caps omega <= 0.1, nu <= 2.
# Also writes the iteration-3 mechanism's metrics (algo.safety_metrics).
dualist_bounds: authors_scaled   # authors: dual_gps.py / dualism.py, 29f206b (above)
good_bad_model: open_loop        # authors: robolearn/utils/policy_utils.py fit_linear_gaussian_policy, 71b8071
good_bad_cov: 0.03               # authors: scenarios/iros2018/scenario.py l. 635-636 min_good_var / min_bad_var, 1e44806
chi: 0.4                         # authors: dmdgps.yaml l. 94 kl_good, b22baeb (per step, cons_per_step False)
xi: 60.0                         # authors: dmdgps.yaml l. 93 kl_bad, b22baeb
max_omega: 0.1                   # authors: dmdgps.yaml l. 97 max_omega, b22baeb
max_nu: 2.0                      # authors: dmdgps.yaml l. 96 max_nu, b22baeb
kl_tol: 0.1                      # authors: scenario.py l. 584-586 step/bad/good_tol, 1e44806
min_bad_mult: 0.1                # authors: scenario.py l. 623 min_bad_mult, 1e44806
max_bad_mult: 3.0                # authors: scenario.py l. 624 max_bad_mult, 1e44806
safety_metrics: true             # ours: the columns of dgps/algo/metrics.py safety_metrics
