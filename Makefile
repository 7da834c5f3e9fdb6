PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
CORE := $(VENV)/.installed-core
TEST := $(VENV)/.installed-test

.PHONY: demo test docs setup clean

# torch first, pinned to the CPU wheel; then ascent (demo: nothing else; test: the test extras)
$(CORE): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q torch==2.13.0
	$(BIN)/python -m pip install -q -e .
	touch $(CORE)

$(TEST): $(CORE) pyproject.toml
	$(BIN)/python -m pip install -q -e ".[test]"
	touch $(TEST)

setup: $(TEST)

demo: $(CORE)
	$(BIN)/ascent train reinforce CartPole-v1 --target 495

test: $(TEST)
	$(BIN)/ruff check ascent benchmarks tests
	$(BIN)/python -m compileall -q ascent tests  # the tests start ~250 Python processes: with PYTHONDONTWRITEBYTECODE set (as here) each would compile ascent anew
	$(BIN)/mypy
	$(BIN)/python -m pytest -n auto --dist loadgroup  # one worker per core; tests/conftest.py keeps the tests sharing a module fixture on one worker

docs: $(TEST)
	$(BIN)/mkdocs build --strict -q

clean:
	rm -rf $(VENV) runs site
