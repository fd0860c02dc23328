# QuadRace: `make demo` and `make test` set up .venv on first use, then run.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test test-other-blas demo bench repro lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	# CPU build of torch first, so stable-baselines3 does not pull a CUDA build.
	$(PY) -m pip install torch==2.13.0
	# the cluster extra (Ray), so that make test covers the Ray paths of quadrace_env.distributed
	$(PY) -m pip install -e '.[dev,cluster]'
	# compile the environments' numba kernels into numba's cache (the first env step of a fresh
	# process then loads them instead of compiling for seconds)
	$(PY) -m quadrace_env.envs warm
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

# the planner, env and train tests again under another OpenBLAS kernel and thread count, which
# stand in for another CPU: a test that rests on one machine's round-off fails here (CI runs it)
OTHER_BLAS := OPENBLAS_CORETYPE=Sandybridge OPENBLAS_NUM_THREADS=2
MACHINE_TESTS := \
	tests/unit/planners/test_planner.py \
	tests/unit/planners/test_direct.py \
	tests/unit/planners/test_optimal.py \
	tests/unit/planners/test_heading.py \
	tests/unit/planners/test_wsa.py \
	tests/unit/planners/test_references.py \
	tests/unit/quadrace_env/envs/test_envs.py \
	tests/unit/train/test_teacher.py \
	tests/unit/train/test_train.py \
	tests/unit/quadrace_env/test_kernels.py \
	tests/integration/test_hostile.py \
	tests/integration/test_hostile_library.py \
	tests/integration/test_hostile_runs.py \
	tests/integration/test_hostile_envs.py \
	tests/unit/planners/test_path_sensitivity.py \
	tests/unit/planners/test_clearance.py \
	tests/unit/quadrace_env/test_simulate.py \
	tests/unit/train/test_lean_ppo.py
# (less the two longest direct-method solves, 5 min of CI, which the first pass runs)
LONGEST := --deselect \
	tests/unit/planners/test_direct.py::test_direct_optimised_heading_stays_in_the_cone_and_beats_bspline \
	--deselect tests/unit/planners/test_direct.py::test_flying_start_gets_graded_knots_and_a_short_thrust_ramp
test-other-blas: $(STAMP)
	$(OTHER_BLAS) $(PY) -m pytest -q -p no:cacheprovider $(MACHINE_TESTS) $(LONGEST)

demo: $(STAMP)
	$(PY) -m quadrace_env demo --out outputs/demo
	$(PY) -m planners demo --out outputs/demo
	$(PY) -m controllers demo --plan outputs/demo/plan.npz --out outputs/demo
	$(PY) -m quadrace_env.envs demo --out outputs/demo
	$(PY) -m train evaluate --run-dir train/pretrained/track_residual --episodes 3 \
	    --wind-speed 5 --out outputs/demo/pretrained
	$(PY) -m train evaluate --run-dir train/pretrained/race_dagger --episodes 3 \
	    --out outputs/demo/racer

bench: $(STAMP)
	$(PY) benchmarks/bench_dynamics.py
	$(PY) benchmarks/bench_envs.py

repro: $(STAMP)
	$(PY) benchmarks/bench_reproducibility.py --update-docs docs/results.md

lint: $(STAMP)
	$(PY) -m ruff check quadrace_env planners controllers train tests benchmarks studies
	$(VENV)/bin/lint-imports

clean:
	rm -rf $(VENV) outputs .pytest_cache
