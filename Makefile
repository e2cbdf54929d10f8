# One-command entry points for a fresh machine with Python 3.11.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: run test test-unit test-nojit test-compose test-faults lint bench install install-latest lock clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)

# The exact versions of requirements/lock-test.txt (hashes checked), then this project as an editable install: every
# machine gets the environment the tests and the README's numbers were made with.
$(VENV)/.installed: pyproject.toml requirements/lock-test.txt | $(BIN)/python
	$(BIN)/pip install --require-hashes -r requirements/lock-test.txt
	$(BIN)/pip install --no-deps --no-build-isolation -e .
	touch $@

install: $(VENV)/.installed

# The newest releases pyproject.toml allows instead of the locked ones (results may then differ in the last bits:
# see "Reproducibility" in the README).
install-latest: | $(BIN)/python
	$(BIN)/pip install --upgrade --upgrade-strategy eager -e '.[test]'
	touch $(VENV)/.installed

# Regenerate the lock files from pyproject.toml (the newest releases it allows, for every platform), with uv.
LOCK_TOOLS ?= .lock-tools
lock:
	test -x $(LOCK_TOOLS)/bin/uv || ($(PYTHON) -m venv $(LOCK_TOOLS) && $(LOCK_TOOLS)/bin/pip install -q uv)
	$(LOCK_TOOLS)/bin/uv pip compile pyproject.toml --universal --python-version 3.11 --generate-hashes -q \
		--custom-compile-command "make lock" -o requirements/lock.txt
	$(LOCK_TOOLS)/bin/uv pip compile pyproject.toml requirements/build.in --extra test --universal \
		--python-version 3.11 --generate-hashes -q --custom-compile-command "make lock" -c requirements/lock.txt \
		-o requirements/lock-test.txt

PROBLEM ?= viapoint
RUNS ?= 10
EPISODES ?= 1000

# The main job: a policy-search experiment on this machine (router and one worker per core started for you).
run: install
	OPENBLAS_NUM_THREADS=1 $(BIN)/approxik run --problem $(PROBLEM) --runs $(RUNS) --episodes $(EPISODES) \
		--out out/$(PROBLEM)-$(RUNS)x$(EPISODES) --resume-if-present

test: install
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q -m "not compose and not faults"

# The fault suite: router restarts, frozen processes, a partition, kills, a poison episode, a straggler (about
# 5 minutes; tests/test_faults.py)
test-faults: install
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q -m faults

# docker compose as the README runs it: needs root or a Docker engine (started, or installed from Debian's docker.io,
# when missing); builds the image (5-10 minutes the first time)
test-compose: install
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q -m compose -rs

# The unit tier: no processes started, no packages built (well under a minute once the kernels are compiled).
# ruff: pyflakes, pycodestyle, numpydoc docstrings, import order, bugbear, sorted __all__, no unused noqa;
# mypy: approxik/ and protocol/
# (configured in pyproject.toml)
lint: install
	$(BIN)/ruff check .
	$(BIN)/mypy

test-unit: install
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q -m "not slow"

# The kernel tests with numba's JIT off: the kernels run as plain Python, which checks their Python semantics
# (bounds and types are enforced, integer division by zero raises) against the same expectations.
test-nojit: install
	NUMBA_DISABLE_JIT=1 OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q -m "kernels and not slow"

bench: install
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m benchmarks.ik
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m benchmarks.rollout
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m benchmarks.service

clean:
	rm -rf $(VENV) $(LOCK_TOOLS) build *.egg-info
