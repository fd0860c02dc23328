# QuadRace: `make demo` and `make test` set up .venv on first use, then run.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup test demo bench lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --upgrade pip
	# CPU build of torch first, so stable-baselines3 does not pull a CUDA build.
	$(PY) -m pip install torch==2.13.0
	$(PY) -m pip install -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q

demo: $(STAMP)
	$(PY) -m quadrace_env demo --out outputs/demo
	$(PY) -m planners demo --out outputs/demo
	$(PY) -m controllers demo --plan outputs/demo/plan.npz --out outputs/demo
	$(PY) -m quadrace_env.envs demo --plan outputs/demo/plan.npz --out outputs/demo
	$(PY) -m train evaluate --run-dir train/pretrained/track_residual --episodes 3 \
	    --wind-speed 5 --out outputs/demo/pretrained
	$(PY) -m train evaluate --run-dir train/pretrained/race_dagger --episodes 3 \
	    --out outputs/demo/racer

bench: $(STAMP)
	$(PY) benchmarks/bench_dynamics.py
	$(PY) benchmarks/bench_envs.py

lint: $(STAMP)
	$(PY) -m ruff check quadrace_env planners controllers train tests benchmarks studies

clean:
	rm -rf $(VENV) outputs .pytest_cache
