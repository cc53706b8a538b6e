# taichi-quad: `make demo` runs the main job, `make test` the test suite (notebooks included),
# `make test-fast` all but the slow tests (subprocesses, torchrun, PPO, compare, notebooks).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install test test-fast demo bench lint clean

install: $(STAMP)

# The CPU build of torch that lies on this disk goes in first, so that resolving
# the project's `torch>=2.2` never downloads a multi-GB CUDA build.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev,deploy,gym]'
	$(PY) -m ipykernel install --sys-prefix --name python3 >/dev/null
	touch $(STAMP)

test: install
	$(PY) -m pytest -q tests

test-fast: install
	$(PY) -m pytest -q -m "not slow" tests

demo: install
	$(VENV)/bin/taichi-quad demo --out runs/demo

bench: install
	$(VENV)/bin/taichi-quad bench --json runs/bench.json

clean:
	rm -rf $(VENV) runs

lint: install
	$(VENV)/bin/ruff check .
