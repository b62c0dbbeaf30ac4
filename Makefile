# One-command entry points. Every target creates the virtual environment first if it is missing.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
# One Warp kernel cache per checkout, so parallel checkouts never fill the same cache at once.
export WARP_CACHE_PATH ?= $(CURDIR)/.cache/warp
export PYTHONHASHSEED := 0

.PHONY: setup run test test-slow test-all bench bench-learning demo figures sweeps sweep-planar3 sweep-arm7 sweep-dynamics sweep-planar3-authors sweep-planar3-rank-by sweep-planar3-batch clean

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# torch first and pinned: an unpinned resolve would pull a multi-GB CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	touch $(STAMP)

run: $(STAMP)
	$(PY) -m dgps.train

demo: $(STAMP)
	$(PY) -m physics.demo

test: $(STAMP)
	$(PY) -m pytest -q

test-slow: $(STAMP)
	$(PY) -m pytest -q -m slow

test-all: $(STAMP)
	$(PY) -m pytest -q -m ''

bench: $(STAMP)
	$(PY) -m bench

# Iterations to 0.10 / 0.05 m over seeds (bench/README.md); other arguments replace the defaults:
# make bench-learning ARGS="--seeds 0-4 --baseline-rev HEAD~1 -- algo=dmdgps iterations=30"
BENCH_LEARNING_ARGS ?= --seeds 0,1,2 -- algo=mdgps iterations=25
bench-learning: $(STAMP)
	$(PY) -m bench.learning $(or $(ARGS),$(BENCH_LEARNING_ARGS))

# make figures: every figure and table of RESULTS.md from the run directories of the sweeps
# (runs/sweeps/<task> -> results/<task>); make figures SWEEP=<multirun dir> [OUT=<dir>]: one sweep
figures: $(STAMP)
ifdef SWEEP
	$(PY) -m dgps.tools.sweep_report $(SWEEP) $(if $(OUT),--out $(OUT))
else
	@for t in planar3 arm7 planar3_authors; do if [ -d runs/sweeps/$$t ]; then \
		echo "runs/sweeps/$$t -> results/$$t"; $(PY) -m dgps.tools.sweep_report runs/sweeps/$$t --out results/$$t || exit 1; fi; done
	@# each ablation of the authors' set-up is one MDGPS group of its own (its runs file's @GROUP)
	@for a in runs/sweeps/planar3_authors_ablation/runs/*/; do if [ -d "$$a" ]; then g=$$(basename $$a); \
		echo "$$a -> results/planar3_authors_ablation/$$g"; \
		$(PY) -m dgps.tools.sweep_report $$a --out results/planar3_authors_ablation/$$g --no-figures || exit 1; fi; done
endif

# The sweeps behind RESULTS.md: seeds 0-9 on planar3 and 0-4 on arm7, N_JOBS parallel processes,
# each experiment one command (make sweep-planar3, ...), then `make figures SWEEP=runs/sweeps/<task>`.
N_JOBS ?= 2
PLANAR_SEEDS ?= 0,1,2,3,4,5,6,7,8,9
ARM_SEEDS    ?= 0,1,2,3,4
PLANAR_ITERS ?= 25
ARM_ITERS    ?= 50
SWEEP_ARGS = --multirun hydra/launcher=joblib hydra.launcher.n_jobs=$(N_JOBS) \
	record=false figures=false progress=false pipeline=false
PLANAR = $(SWEEP_ARGS) task=planar3 seed=$(PLANAR_SEEDS) iterations=$(PLANAR_ITERS)
ARM    = $(SWEEP_ARGS) task=arm7 seed=$(ARM_SEEDS) iterations=$(ARM_ITERS)
sweeps: sweep-planar3 sweep-arm7 sweep-dynamics
# one solver thread and no pipeline thread per job: N_JOBS processes already share the cores
# (results do not depend on either)
sweep-planar3 sweep-arm7 sweep-dynamics: export DGPS_LQG_THREADS = 1

# planar3: MDGPS, B-MDGPS and D-MDGPS with the mild bounds (bounds=mild, the default, solved to
# 2 %: MDGPS runs at that tolerance, to be paired with) and with the authors' (bounds=authors,
# 10 %); beside that MDGPS: B- and D-MDGPS with the relative bounds (bounds=relative, 0.85/1.15,
# and 0.9/1.12 just outside the tolerance's band) and the adaptive ones (bounds=adaptive), and
# MDGPS without the 1/6 and 2/6 worst samples. arm7: the mild and the authors' bounds, each
# beside the MDGPS of its tolerance
sweep-planar3: $(STAMP)
	$(PY) -m dgps.train $(PLANAR) algo=mdgps,bmdgps,dmdgps bounds=mild hydra.sweep.dir=runs/sweeps/planar3/mild_tol
	$(PY) -m dgps.train $(PLANAR) algo=bmdgps,dmdgps bounds=relative hydra.sweep.dir=runs/sweeps/planar3/relative
	$(PY) -m dgps.train $(PLANAR) algo=mdgps,bmdgps,dmdgps bounds=authors hydra.sweep.dir=runs/sweeps/planar3/authors_bounds
	$(PY) -m dgps.train $(PLANAR) algo=mdgps_drop_worst algo.drop_worst=1,2 bounds=authors \
		hydra.sweep.dir=runs/sweeps/planar3/drop_worst
	$(PY) -m dgps.train $(PLANAR) algo=bmdgps,dmdgps bounds=adaptive hydra.sweep.dir=runs/sweeps/planar3/adaptive
	$(PY) -m dgps.train $(PLANAR) algo=bmdgps,dmdgps bounds=relative algo.chi_rel=0.9 algo.xi_rel=1.12 \
		hydra.sweep.dir=runs/sweeps/planar3/edge_bounds

sweep-arm7: $(STAMP)
	$(PY) -m dgps.train $(ARM) algo=mdgps,bmdgps,dmdgps bounds=mild hydra.sweep.dir=runs/sweeps/arm7/mild_tol
	$(PY) -m dgps.train $(ARM) algo=mdgps,bmdgps,dmdgps bounds=authors hydra.sweep.dir=runs/sweeps/arm7/authors_bounds

# D-MDGPS with analytic dynamics; with sweep-planar3's fitted runs beside it, the paired
# analytic - fitted comparison (make figures SWEEP=runs/sweeps/planar3)
sweep-dynamics: $(STAMP)
	$(PY) -m dgps.train $(PLANAR) algo=dmdgps dynamics=analytic hydra.sweep.dir=runs/sweeps/planar3/analytic

# The authors' set-up (task=planar3_authors preset=authors, docs/authors_scenario.md), 50 iterations,
# one run per line of each runs file, N_JOBS at a time (on a 16-core machine:
# JOBS=16 bash bench/gpu_sweep.sh start ..., bench/README.md): MDGPS, B-, D- and G-MDGPS (good bound
# only), B- and D-MDGPS with the authors' multiplier swap (algo.multiplier_order=authors) on seeds
# 0-9; MDGPS and the swapped D- and B-MDGPS on seeds 10-29 too (the main safety claim over 30 seeds); and
# MDGPS with one of the authors' settings at a time put back to ours, seeds 0-2
AUTHORS_SWEEP = PYTHON=$(PY) JOBS=$(N_JOBS) WARM_CACHE=$(WARP_CACHE_PATH) bash bench/gpu_sweep.sh run
sweep-planar3-authors: $(STAMP)
	$(AUTHORS_SWEEP) bench/planar3_authors_runs.txt runs/sweeps/planar3_authors/main iterations=50
	$(AUTHORS_SWEEP) bench/planar3_authors_seeds10_29_runs.txt runs/sweeps/planar3_authors/main_s10_29 iterations=50
	$(AUTHORS_SWEEP) bench/planar3_authors_ablation_runs.txt runs/sweeps/planar3_authors_ablation/runs iterations=50

# The default planar3 task with g and b ranked by the safe-distance cost instead of the total cost
# (algo.rank_by=safety against cost), D-MDGPS, seeds 0-9, 50 iterations: does steering away from the
# least safe sample, rather than the costliest, make exploration safer where the two differ?
sweep-planar3-rank-by: $(STAMP)
	$(AUTHORS_SWEEP) bench/planar3_rank_by_runs.txt runs/sweeps/planar3/rank_by iterations=50

# The main planar3 sweep as one process (dgps.batch: every run in lockstep, bitwise each run alone):
# MDGPS, B- and D-MDGPS, mild bounds, seeds 0-9, 50 iterations; about 26 minutes on 2 cores
# (RESULTS.md, "Many runs in one process"; then make figures SWEEP=runs/batch_sweep/planar3 OUT=...)
sweep-planar3-batch: $(STAMP)
	$(PY) -m dgps.batch --seeds 0-9 --variant algo=mdgps --variant algo=bmdgps --variant algo=dmdgps \
		--out runs/batch_sweep/planar3 -- iterations=50 record=false progress=false

clean:
	rm -rf $(VENV) .cache .pytest_cache
