# surgkit: the two set-up commands are `make demo` and `make test`; both create .venv.
SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
SURGKIT := $(VENV)/bin/surgkit
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: venv demo test bench bench-ingest reproduce clean-demo

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -e '.[test]'
	touch $@

venv: $(VENV)/.installed

## demo: the main pipeline on small synthetic data (generate, train, evaluate, closed loop); < 10 min
demo: venv
	$(PY) -m surgkit.demo --out data/demo --checkpoints checkpoints/demo

## test: the test suite
test: venv
	$(PY) -m pytest

## bench-ingest: JIGSAWS ingest MB/s vs bare pandas.read_csv, and HDF5 window reads vs numpy
bench-ingest: venv
	$(SURGKIT) bench ingest --json-out data/bench_ingest.json

bench: bench-ingest

clean-demo:
	rm -rf data/demo checkpoints/demo
