# The whole set-up is `make test` or `make demo` on a fresh machine (Python 3.11, offline but for package registries).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo_out
PYTEST_ARGS ?=

.PHONY: install test test-fast demo bench clean

$(STAMP): pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -e ".[test]"
	@# nuscenes-devkit 1.2.0 pins numpy<2, which jax cannot use; its runtime deps are in pyproject.toml.
	$(PY) -m pip install -q --disable-pip-version-check --no-deps nuscenes-devkit==1.2.0
	@touch $(STAMP)

install: $(STAMP)

# --durations: the slowest tests are printed with every run, so a test that grows is seen. Two pytest-xdist workers,
# one test file each at a time (a file's module fixtures are built once): on 2 cores one worker compiles or waits on
# a child process while the other runs. TEST_WORKERS=0 runs in this process, one test at a time.
TEST_WORKERS ?= 2
TEST_PARALLEL := $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)
test: install
	$(PY) -m pytest -q --durations=15 $(TEST_PARALLEL) $(PYTEST_ARGS) tests

# Everything but the tests marked slow (subprocess, multi-process and end-to-end runs).
test-fast: install
	$(PY) -m pytest -q --durations=15 $(TEST_PARALLEL) -m "not slow" $(PYTEST_ARGS) tests

demo: install
	$(VENV)/bin/mvlad demo --out $(DEMO_OUT)

bench: install
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache
