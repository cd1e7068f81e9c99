# The two commands: `make reproduce` and `make test`. Both bootstrap .venv first.
PYTHON ?= python3

# glibc's malloc backs its large blocks with transparent huge pages (2 MiB)
# instead of 4 KiB pages. XLA:CPU maps a fresh temporary buffer on every call
# of a compiled program; for value_and_grad through a rollout it holds the
# scan's residuals (about 280 MB at batch 4096, 400 steps), and faulting it in
# 4 KiB at a time cost 62,000 page faults and 0.15 s of system time a call
# (paper preset: value_and_grad 0.72 -> 0.64 s, khepera 2.8 -> 2.5 s,
# forward unchanged; measured side by side, results/README.md). Other glibc
# versions ignore the tunable; a GLIBC_TUNABLES already set is kept.
export GLIBC_TUNABLES ?= glibc.malloc.hugetlb=1
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: reproduce test test-fast lint format docs bench clean venv

venv: $(STAMP)

# Re-install only when pyproject.toml changed since the last install.
$(STAMP): pyproject.toml
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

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

# The suite runs in two pytest-xdist workers (-n 2, one per CI core); with
# --dist loadfile each test file stays in one worker, so its module-scoped
# fixtures and compiled functions are built once. The crash once seen in one
# whole-suite process (XLA:CPU's compiler segfaulting or aborting in
# tests/optim/test_ga.py after ~1000 tests) traces to vm.max_map_count (65530):
# every XLA:CPU executable a JAX cache keeps alive holds about three memory
# mappings, the count only grew (19,500 after 132 tests of one half), and at
# the limit XLA:CPU fails with "LLVM compilation error: Cannot allocate
# memory" and segfaults. tests/conftest.py therefore clears JAX's caches after
# every test module, which bounds the count to one module's compilations (a
# worker peaked at 13,743). --no-loadscope-reorder keeps the file order
# tests/conftest.py sets (the files with the most `slow` tests first): xdist's
# own order (the files with the most tests first) would start the long
# end-to-end files, which hold few tests, last, for one worker alone while
# the other idles. --durations=15 lists the slowest tests.
PYTEST := $(PY) -m pytest -q -n 2 --dist loadfile --no-loadscope-reorder
test: lint docs
	$(PYTEST) --durations=15 tests

# The inner loop: every test but those marked `slow` (the end-to-end --quick
# runs of experiments/, the benchmarks, the notebooks, the fault-kill children,
# and the unit tests that take ten seconds or more: the float64
# kernel-vs-reference comparisons, the optimisers' multi-step runs); no lint,
# no docs. CI runs `make test`, which runs them all.
test-fast: $(STAMP)
	$(PYTEST) -m "not slow" --durations=10 tests

# QUICK=1 runs the same code at toy size.
reproduce: $(STAMP)
	$(PY) -m experiments.reproduce $(if $(QUICK),--quick)

bench: $(STAMP)
	$(PY) -m experiments.bench_rollout

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache docs/api
