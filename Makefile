# taichi-quad: `make demo` runs the main job, `make test` the test suite (notebooks included),
# `make test-fast` all but the slow tests (subprocesses, torchrun, PPO, compare, notebooks),
# `make docs` the documentation site (site/, warnings are errors).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install test test-fast demo bench lint docs clean

install: $(STAMP)

# The CPU build of torch that lies on this disk goes in first, so that resolving
# the project's `torch>=2.2` never downloads a multi-GB CUDA build.
$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev,deploy,gym,docs]'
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

docs: install
	NO_MKDOCS_2_WARNING=1 $(VENV)/bin/mkdocs build --strict --quiet

clean:
	rm -rf $(VENV) runs site

lint: install
	$(VENV)/bin/ruff check .
