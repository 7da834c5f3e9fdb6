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

# pip byte-compiles what it installs one file at a time; compileall does the test extras' ~20,000
# files on every core instead (torch, compiled above, is left out of the scan). With
# PYTHONDONTWRITEBYTECODE set, as on this project's CI host, nothing would compile them later, and
# every import in every test process would compile from source.
$(TEST): $(CORE) pyproject.toml
	$(BIN)/python -m pip install -q --no-compile -e ".[test]"
	$(BIN)/python -c 'import compileall, re, sysconfig; compileall.compile_dir(sysconfig.get_paths()["purelib"], rx=re.compile(r"site-packages/torch/"), quiet=2, workers=0)'
	touch $(TEST)

setup: $(TEST)

demo: $(CORE)
	$(BIN)/ascent train reinforce CartPole-v1 --target 495

test: $(TEST)
	$(BIN)/ruff check ascent benchmarks tests
	$(BIN)/python -m compileall -q ascent tests  # the tests start ~250 Python processes: with PYTHONDONTWRITEBYTECODE set (as here) each would compile ascent anew
	$(MAKE) --no-print-directory -j 2 typecheck pytest  # mypy (one core, ~25 s) beside the suite's start

typecheck: $(TEST)
	$(BIN)/mypy

pytest: $(TEST)
	$(BIN)/python -m pytest -n auto --dist loadgroup  # one worker per core; tests/conftest.py keeps the tests sharing a module fixture on one worker

docs: $(TEST)
	$(BIN)/mkdocs build --strict -q

clean:
	rm -rf $(VENV) runs site
