# The accelerated implementations (the default; dgps/run/accel.py): the fused Warp sweep of the dual
# solver, the Warp expected-cost kernel, the whole-horizon Warp rollout kernels (features and
# controller inside) with the simulator's Warp FK, and the packed Adam loop (in a child process
# with the pipeline). On device=cpu, or on device=cuda (accel=gpu says so).
name: cpu
sweep: warp
expected_cost: warp
rollouts: kernels
supervised: packed
