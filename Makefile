# One-command entry points for a fresh machine with Python 3.11.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin

.PHONY: run test bench install clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/pip install -e '.[test]'
	touch $@

install: $(VENV)/.installed

# The main job: the IK benchmark (the experiment runner replaces it once it exists).
run: install
	OPENBLAS_NUM_THREADS=1 $(BIN)/python benchmarks/ik.py

test: install
	OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest -q

bench: install
	OPENBLAS_NUM_THREADS=1 $(BIN)/python benchmarks/ik.py
	OPENBLAS_NUM_THREADS=1 $(BIN)/python benchmarks/rollout.py

clean:
	rm -rf $(VENV) build *.egg-info
