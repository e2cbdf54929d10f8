# One-command entry points for a fresh machine with Python 3.11.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: run test test-unit test-nojit lint bench install clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/pip install -e '.[test]'
	touch $@

install: $(VENV)/.installed

PROBLEM ?= viapoint
RUNS ?= 10
EPISODES ?= 1000

# The main job: a policy-search experiment on this machine (router and one worker per core started for you).
run: install
	OPENBLAS_NUM_THREADS=1 $(BIN)/approxik run --problem $(PROBLEM) --runs $(RUNS) --episodes $(EPISODES) \
		--out out/$(PROBLEM)-$(RUNS)x$(EPISODES) --resume-if-present

test: install
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q

# The unit tier: no processes started, no packages built (well under a minute once the kernels are compiled).
# ruff: pyflakes, pycodestyle and numpydoc docstring rules (configured in pyproject.toml)
lint: install
	$(BIN)/ruff check .

test-unit: install
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q -m "not slow"

# The kernel tests with numba's JIT off: the kernels run as plain Python, which checks their Python semantics
# (bounds and types are enforced, integer division by zero raises) against the same expectations.
test-nojit: install
	NUMBA_DISABLE_JIT=1 OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q -m "kernels and not slow"

bench: install
	OPENBLAS_NUM_THREADS=1 $(BIN)/python benchmarks/ik.py
	OPENBLAS_NUM_THREADS=1 $(BIN)/python benchmarks/rollout.py
	OPENBLAS_NUM_THREADS=1 $(BIN)/python benchmarks/service.py

clean:
	rm -rf $(VENV) build *.egg-info
