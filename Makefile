# transpose_jax — quick start: `make demo` (train + evaluate the synthetic fruit default), `make test`.
VENV ?= .venv
PYTHON ?= python3
PY := $(VENV)/bin/python
# Extra packages for the test venv (CI adds torch's CPU build for the PyTorch-parity tests).
TEST_EXTRAS ?=
# pytest-xdist processes: the suite is bound by single-threaded XLA compiles, so two processes on
# 2 cores run it in about 0.7 of the time of one. Whole files per process (module fixtures).
TEST_WORKERS ?= 2
DEMO_CONFIG ?= configs/fruit_synthetic.py
DEMO_WORKDIR ?= runs/fruit_synthetic

.PHONY: demo test bench lint clean

$(VENV)/.stamp-base: pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e .
	touch $@

$(VENV)/.stamp-test: pyproject.toml $(VENV)/.stamp-base
	$(PY) -m pip install -q -e '.[test]' $(TEST_EXTRAS)
	touch $@

demo: $(VENV)/.stamp-base
	$(PY) bin/train --config $(DEMO_CONFIG) --workdir $(DEMO_WORKDIR)
	$(PY) bin/evaluate --config $(DEMO_CONFIG) --workdir $(DEMO_WORKDIR) --split test

lint: $(VENV)/.stamp-test
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

test: lint
	$(VENV)/bin/pytest -q -ra -n $(TEST_WORKERS) --dist loadfile

bench: $(VENV)/.stamp-test
	$(PY) benchmarks/run.py

clean:
	rm -rf $(VENV) runs .pytest_cache .ruff_cache
