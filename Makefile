PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
CORE := $(VENV)/.installed-core
TEST := $(VENV)/.installed-test

.PHONY: demo test typecheck pytest docs setup clean

# pip byte-compiles what it installs one file at a time: torch's 2,300 files took 42 s of a fresh
# clone's setup (9 s uncompiled), the test extras' ~20,000 more, most of which nothing imports.
# Everything installs uncompiled, and the demo, test and docs runs write the bytecode of what they
# import, once (BYTECODE: ~2 s at the first `import torch`). With PYTHONDONTWRITEBYTECODE set, as on
# this project's CI host, nothing would ever compile them, and every import in each of the tests'
# ~250 processes would compile from source.
BYTECODE := PYTHONDONTWRITEBYTECODE=
NO_COMPILE := $(BIN)/python -m pip install -q --no-compile

# torch first, pinned to the CPU wheel; then ascent (demo: nothing else; test: the test extras)
$(CORE): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(NO_COMPILE) torch==2.13.0
	$(NO_COMPILE) -e .
	touch $(CORE)

$(TEST): $(CORE) pyproject.toml
	$(NO_COMPILE) -e ".[test]"
	touch $(TEST)

setup: $(TEST)

demo: $(CORE)
	$(BYTECODE) $(BIN)/ascent train reinforce CartPole-v1 --target 495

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
