#!/usr/bin/env bash
# The GPU batch of the suite (run on the lent machine after bench/gpu_setup.sh): CUDA tests, then
# the physics, lqg and whole-iteration benchmarks. Outputs go to $OUT (or ./gpu_out).
set -uo pipefail
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
export PYTHONPATH=/tmp/site:$PWD WARP_CACHE_PATH=${WARP_CACHE_PATH:-/tmp/wc} PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
python3 -m pytest -q -p no:cacheprovider -m cuda tests/test_physics_cuda.py tests/test_lqg_dual.py \
  tests/test_policy.py tests/test_dynamics_fit.py tests/test_robots.py 2>&1 | tail -15 | tee "$OUT/cuda_tests.log"
timeout "${PHYS_TIMEOUT:-200}" python3 -m bench.physics --device cuda --batch 24,1024,4096 2>&1 \
  | grep -v '^Module' | tee "$OUT/bench_physics_cuda.txt"
timeout "${LQG_TIMEOUT:-150}" python3 -m bench.lqg --device cuda --sizes 4,64,1024 --max-candidates 16384 \
  --ref-repeats 1 2>&1 | tee "$OUT/bench_lqg_cuda.txt"
timeout "${ITER_TIMEOUT:-150}" python3 -m bench.iteration --device cuda --iterations 3 2>&1 \
  | grep -v 'infeasible\|^Module' | tee "$OUT/bench_iteration_cuda.txt"
