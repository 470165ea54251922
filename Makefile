# Two commands that work on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
TEST_STAMP := $(VENV)/.installed-test

.PHONY: demo test test-fast clean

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

# Two steps: the quick suite, then the long checks (whole studies, subprocesses, 40 s runs);
# one compilation cache serves both (tests/conftest.py).
test: $(TEST_STAMP)
	FTSMC_TEST_CACHE=$(CURDIR)/.jit-cache $(BIN)/python -m pytest -q -m "not slow" --durations=10
	FTSMC_TEST_CACHE=$(CURDIR)/.jit-cache $(BIN)/python -m pytest -q -m slow --durations=10

test-fast: $(TEST_STAMP)
	FTSMC_TEST_CACHE=$(CURDIR)/.jit-cache $(BIN)/python -m pytest -q -m "not slow"

clean:
	rm -rf out .pytest_cache .jit-cache
