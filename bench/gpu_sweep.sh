#!/usr/bin/env bash
# Run many `dgps.train` runs at once on the lent machine's CPU cores (16 on a one-GPU machine),
# each a process of its own with one thread and its own Warp kernel cache, in the background
# (setsid), so that the runs outlive the device call that starts them while the machine is held.
#
# Usage on the device, after bench/gpu_setup.sh (see bench/README.md):
#   [JOBS=K] bash bench/gpu_sweep.sh start|run RUNS_FILE OUT_DIR [COMMON_OVERRIDES...]
#       (start: in the background; run: in the foreground, as `make sweep-planar3-authors` does)
#       one run per non-empty line of RUNS_FILE (that line's Hydra overrides, plus the common
#       ones), at most JOBS (default: the cores) at once, in the file's order, each in
#       OUT_DIR/<line number>_<overrides with spaces as '_'> (a line "@GROUP overrides..." goes
#       to OUT_DIR/GROUP/..., so that one file can hold runs to be reported apart); a run directory that
#       already has a checkpoint resumes from it (dgps.train does that by itself)
#       WARM_CACHE=DIR: a Warp kernel cache filled beforehand (one short run of each variant), copied
#       into every run's own cache, so that N processes do not compile the same kernels N times
#       (not yet tried on a lent machine)
#   bash bench/gpu_sweep.sh status OUT_DIR      # rows in each run's metrics.csv, running or not
#   bash bench/gpu_sweep.sh pack OUT_DIR TARBALL # metrics.csv, config and logs of every run, no
#                                               # checkpoints (they are 60 MB each on arm7)
# `dgps.tools.sweep_report OUT_DIR` reads the unpacked tarball like any multirun directory.
set -uo pipefail
PYTHON=${PYTHON:-python3}
export PYTHONPATH=/tmp/site:$PWD${PYTHONPATH:+:$PYTHONPATH}
cmd=${1:?start, run, status or pack}
shift
case "$cmd" in
start|run)
  runs=${1:?RUNS_FILE}; out=${2:?OUT_DIR}; shift 2
  mkdir -p "$out"
  jobs=${JOBS:-$(nproc)}
  n=0
  : >"$out/queue.txt"
  while IFS= read -r line; do
    [ -z "${line// }" ] && continue
    n=$((n + 1))
    sub=""
    if [ "${line#@}" != "$line" ]; then  # "@GROUP overrides...": the run goes to OUT_DIR/GROUP/
      sub="${line%% *}"; sub="${sub#@}/"; line="${line#* }"
    fi
    name="${n}_$(echo "$line" | tr ' =' '_-' | tr -cd 'A-Za-z0-9._-')"
    dir="$out/$sub$name"
    mkdir -p "$dir" "/tmp/gpu_sweep_warp/$name"
    if [ -n "${WARM_CACHE:-}" ]; then cp -r "$WARM_CACHE"/. "/tmp/gpu_sweep_warp/$name/"; fi
    # one thread per process: the runs already fill the cores (results do not depend on it)
    {
      echo "export WARP_CACHE_PATH=/tmp/gpu_sweep_warp/$name DGPS_LQG_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONUNBUFFERED=1"
      printf '%q ' "$PYTHON" -m dgps.train $line "$@" record=false figures=false progress=false \
        pipeline=false threads=1 "hydra.run.dir=$dir"
      echo ">\"$dir/stdout.log\" 2>&1 </dev/null"
    } >"$dir/run.sh"
    echo "$dir/run.sh" >>"$out/queue.txt"
  done <"$runs"
  # at most JOBS runs at once (default: the cores), in the file's order; `start` in the background
  # (setsid), so that they outlive the device call that starts them while the machine is held,
  # `run` in the foreground (make sweep-planar3-authors)
  echo "$n runs queued in $out, $jobs at a time"
  if [ "$cmd" = run ]; then
    xargs -a "$out/queue.txt" -P "$jobs" -n 1 bash
  else
    setsid nohup xargs -a "$out/queue.txt" -P "$jobs" -n 1 bash >"$out/queue.log" 2>&1 </dev/null &
  fi
  ;;
status)
  out=${1:?OUT_DIR}
  for d in "$out"/*/; do
    rows=0
    [ -f "$d/metrics.csv" ] && rows=$(($(wc -l <"$d/metrics.csv") - 1))
    echo "$(basename "$d"): $rows iterations"
  done
  echo "dgps.train processes running: $(pgrep -fc 'dgps.train' || true)"
  ;;
pack)
  out=${1:?OUT_DIR}; tarball=${2:?TARBALL}
  tar czf "$tarball" --exclude=checkpoints --exclude='*.rrd' -C "$(dirname "$out")" "$(basename "$out")"
  ls -la "$tarball"
  ;;
*)
  echo "unknown command $cmd (start, run, status or pack)" >&2
  exit 2
  ;;
esac
