# Trajectory optimization only: the KL trust region is centred on the previous local controller
# (no global policy, no supervised step). The baseline that tells whether the local update itself
# learns the task.
name: trajopt
use_good: false
use_bad: false
drop_worst: 0
kl_reference: previous
train_policy: false
