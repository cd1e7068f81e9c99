# The two commands: `make reproduce` and `make test`. Both bootstrap .venv first.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
REPRO_STAMP := $(VENV)/.installed-evosax

.PHONY: reproduce test lint format docs bench clean venv

venv: $(STAMP)

# Re-install only when pyproject.toml changed since the last install.
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

# make reproduce also installs the optional evosax extra (the outside GA check).
$(REPRO_STAMP): $(STAMP)
	$(PY) -m pip install --quiet -e '.[dev,evosax]'
	@touch $(REPRO_STAMP)

lint: $(STAMP)
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/ruff check .

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

# The API reference (pdoc) from the docstrings, into docs/api/ (git-ignored);
# any pdoc warning is an error, so through make test a broken docstring fails CI.
docs: $(STAMP)
	$(PY) docs/build_api.py --strict

# Two pytest processes: in one process XLA:CPU's compiler aborted (twice, in
# tests/test_ga.py) after about a thousand tests had compiled; each half
# passes on its own (root cause not found yet, see the closing note).
test: lint docs
	$(PY) -m pytest -q tests/experiments tests/fault tests/fuzz tests/hardware \
		tests/optim tests/sweep $(wildcard tests/test_[a-f]*.py)
	$(PY) -m pytest -q $(wildcard tests/test_[g-z]*.py)

# QUICK=1 runs the same code at toy size.
reproduce: $(REPRO_STAMP)
	$(PY) -m experiments.reproduce $(if $(QUICK),--quick)

bench: $(STAMP)
	$(PY) -m experiments.bench_rollout

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache docs/api
