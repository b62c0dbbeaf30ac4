# @package _global_
# accel=cpu's accelerated implementations on the GPU: sets device=cuda (CUDA must be available;
# device=cuda:N picks another card).
device: cuda
accel:
  name: gpu
  sweep: warp
  expected_cost: warp
  rollouts: kernels
  supervised: packed
