# @package _global_
# Trajectory optimization only: the KL trust region is centred on the previous local controller
# (no global policy, no supervised step). The baseline that tells whether the local update itself
# learns the task.
algo:
  name: trajopt
  use_good: false
  use_bad: false
  drop_worst: 0
  kl_reference: previous
  train_policy: false
# The final step weighs as a stage step: w1, w2, w3 take the task's w4, w5, w6. With the task's
# own final weights (planar3: w1 = 10 w4, w3 = 1000 w6) the local controllers reach the targets
# and then leave them in the last 15-50 steps, planned by the LQG itself; with these, every
# condition's samples are within 0.05 m by iterations 8-14 on 5 of 5 seeds (RESULTS.md,
# "Trajectory optimization alone"). The task's final weights: task.cost.w1=... (or preset=paper).
task:
  cost:
    w1: ${.w4}
    w2: ${.w5}
    w3: ${.w6}
