# Two commands that work on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test

.PHONY: demo test test-fast test-reference clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(TEST_STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $@ $(STAMP)

demo: $(STAMP)
	$(BIN)/ftsmc reproduce --out out/demo

# The whole suite on both cores (pytest-xdist: JIT compilation is single-threaded, so two
# workers halve the wall time); one compilation cache serves both workers and the
# subprocesses the tests start (tests/conftest.py).
test: $(TEST_STAMP)
	FTSMC_TEST_CACHE=$(CURDIR)/.jit-cache $(BIN)/python -m pytest -q -n 2 --dist loadgroup -m "not reference" \
		--durations=15

test-fast: $(TEST_STAMP)
	FTSMC_TEST_CACHE=$(CURDIR)/.jit-cache $(BIN)/python -m pytest -q -n 2 --dist loadgroup -m "not slow and not reference"

# The simulator against scipy on 26 cases (~45 min on 2 cores with the references computed; set
# FTSMC_REFERENCE_CACHE to a folder to keep them).
test-reference: $(TEST_STAMP)
	FTSMC_TEST_CACHE=$(CURDIR)/.jit-cache $(BIN)/python -m pytest -q -s -m reference

clean:
	rm -rf out .pytest_cache .jit-cache
