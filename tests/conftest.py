import os
import sys
from pathlib import Path

import pytest
import torch

import ascent.plots

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
torch.set_num_threads(1)
# Runs trained inside a test worker draw their curves.png in that worker, as a multi-seed worker
# does: matplotlib is imported once per worker, and the drawing stays on the worker's own core
# (the other core runs the other worker). Every `ascent` subprocess the tests start (the CLI and
# docs tests) still draws through its helper process.
ascent.plots.BACKGROUND = False


@pytest.fixture
def cli_env():
    """Environment for `ascent` subprocesses: tests/ importable for the user-env module tests."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "tests"), env.get("PYTHONPATH", "")])
    return env


def ascent_bin() -> str:
    return str(Path(sys.executable).parent / "ascent")


# Files whose tests may run on different xdist workers: no module-scoped state, each case a
# separate long run (the docs pages). Every other file's tests stay together on one worker, as
# `--dist loadfile` would keep them (their module fixtures start once: a Ray cluster, a trained run).
SPREAD = {"test_docs.py"}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        name = item.path.name
        if name not in SPREAD:
            item.add_marker(pytest.mark.xdist_group(name))
