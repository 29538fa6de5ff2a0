# The whole set-up is `make test` or `make demo` on a fresh machine (Python 3.11, offline but for package registries).
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
DEMO_OUT ?= demo_out
PYTEST_ARGS ?=

.PHONY: install test demo bench clean

$(STAMP): pyproject.toml Makefile
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check -e ".[test]"
	@# nuscenes-devkit 1.2.0 pins numpy<2, which jax cannot use; its runtime deps are in pyproject.toml.
	$(PY) -m pip install -q --disable-pip-version-check --no-deps nuscenes-devkit==1.2.0
	@touch $(STAMP)

install: $(STAMP)

test: install
	$(PY) -m pytest -q $(PYTEST_ARGS) tests

demo: install
	$(VENV)/bin/mvlad demo --out $(DEMO_OUT)

bench: install
	@for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf $(VENV) .pytest_cache
