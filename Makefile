PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
CORE := $(VENV)/.installed-core
TEST := $(VENV)/.installed-test

.PHONY: demo test typecheck pytest docs setup clean

# torch first, pinned to the CPU wheel; then ascent (demo: nothing else; test: the test extras)
$(CORE): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e .
	touch $(CORE)

# pip byte-compiles what it installs one file at a time, ~20,000 files for the test extras, most of
# which no test imports: they install uncompiled, and the test and docs runs write the bytecode of
# what they import, once (BYTECODE below). With PYTHONDONTWRITEBYTECODE set, as on this project's CI
# host, nothing would ever compile them, and every import in each of the tests' ~250 processes
# would compile from source.
$(TEST): $(CORE) pyproject.toml
	$(BIN)/python -m pip install -q --no-compile -e ".[test]"
	touch $(TEST)

BYTECODE := PYTHONDONTWRITEBYTECODE=

setup: $(TEST)

demo: $(CORE)
	$(BIN)/ascent train reinforce CartPole-v1 --target 495

test: $(TEST)
	$(BIN)/ruff check ascent benchmarks tests
	$(MAKE) --no-print-directory -j 2 typecheck pytest  # mypy (one core, ~25 s) beside the suite's start

typecheck: $(TEST)
	$(BIN)/mypy

pytest: $(TEST)
	$(BYTECODE) $(BIN)/python -m pytest -n auto --dist loadgroup  # one worker per core; tests/conftest.py keeps the tests sharing a module fixture on one worker

docs: $(TEST)
	$(BYTECODE) $(BIN)/mkdocs build --strict -q

clean:
	rm -rf $(VENV) runs site
