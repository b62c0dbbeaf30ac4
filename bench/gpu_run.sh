#!/usr/bin/env bash
# The GPU batch of the suite (run on the lent machine after bench/gpu_setup.sh): CUDA tests, then
# the physics, lqg and whole-iteration benchmarks, the iteration scaling table over the number of
# conditions after a profile of one iteration (the profile is shorter; rows of the table print as
# they finish). Outputs go to $OUT (or ./gpu_out).
# SKIP="physics lqg" skips parts (names: tests physics lqg sweep kernels iteration scaling profile).
# sweep: the two LQG sweep kernels side by side (bench.sweep_kernels); kernels: one planar3 D-MDGPS
# iteration with the block sweep kernel and the graphed supervised loop against accel=gpu.
# The tests part runs `pytest -m "cuda and not slow"` (on a fresh machine about 3 min of NVRTC and
# 1 of clang: python -m bench.cuda_compile [--cpu]); CUDA_MARKS=cuda adds the slow arm7 physics
# tests (15 min of NVRTC more: rerun on the warm machine, its kernel cache keeps what was compiled).
set -uo pipefail
OUT=${OUT:-gpu_out}; mkdir -p "$OUT"
SKIP=${SKIP:-}
export PYTHONPATH=/tmp/site:$PWD WARP_CACHE_PATH=${WARP_CACHE_PATH:-/tmp/wc} PYTHONUNBUFFERED=1
want() { [[ " $SKIP " != *" $1 "* ]]; }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
CUDA_MARKS=${CUDA_MARKS:-cuda and not slow}
want tests && timeout "${TESTS_TIMEOUT:-330}" python3 -m pytest -q -p no:cacheprovider -m "$CUDA_MARKS" tests/ 2>&1 | tail -15 | tee "$OUT/cuda_tests.log"
want physics && timeout "${PHYS_TIMEOUT:-200}" python3 -m bench.physics --device cuda --batch 24,1024,4096 2>&1 \
  | grep -v '^Module' | tee "$OUT/bench_physics_cuda.txt"
want lqg && timeout "${LQG_TIMEOUT:-150}" python3 -m bench.lqg --device cuda --sizes 4,64,1024 --max-candidates 65536 \
  --ref-repeats 1 --skip-loop 2>&1 | grep -v '^Module' | tee "$OUT/bench_lqg_cuda.txt"
want sweep && timeout "${SWEEP_TIMEOUT:-150}" python3 -m bench.sweep_kernels --device cuda --sizes 4,64,1024 \
  --solve 2>&1 | grep -v '^Module' | tee "$OUT/bench_sweep_kernels_cuda.txt"
want kernels && timeout "${KERNELS_TIMEOUT:-240}" python3 -m bench.iteration --device cuda --iterations 3 --rounds 1 \
  --overrides accel.sweep=warp_tiles accel.supervised=graphed --baseline-overrides accel.sweep=warp accel.supervised=packed \
  2>&1 | grep -v 'infeasible\|^Module' | tee "$OUT/bench_kernels_cuda.txt"
want iteration && timeout "${ITER_TIMEOUT:-150}" python3 -m bench.iteration --device cuda --iterations 3 2>&1 \
  | grep -v 'infeasible\|^Module' | tee "$OUT/bench_iteration_cuda.txt"
want profile && timeout "${PROFILE_TIMEOUT:-120}" python3 -m bench.gpu_profile --conditions 4 2>&1 \
  | grep -v 'infeasible\|^Module' | tee "$OUT/gpu_profile.txt"
want scaling && timeout "${SCALING_TIMEOUT:-240}" python3 -m bench.iteration --device cuda --iterations "${SCALING_ITERS:-3}" \
  --conditions 4,64,1024 2>&1 | grep -v 'infeasible\|^Module' | tee "$OUT/bench_scaling_cuda.txt"
exit 0
