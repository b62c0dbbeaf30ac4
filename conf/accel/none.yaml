# Every piece on its readable torch reference (dgps/run/accel.py): the batched torch sweep
# (dgps/lqg/sweep.py), the torch forward pass for the expected costs, step-by-step rollouts with
# torch features and controller (dgps.task.rollouts.rollout; EE kinematics by pytorch-kinematics), and
# the plain Adam loop (opt.step() per minibatch). The simulator's physics step stays its Warp
# kernel: it has no torch twin. The same numbers as accel=cpu to rounding, not bitwise.
name: none
sweep: torch
expected_cost: torch
rollouts: steps
supervised: plain
