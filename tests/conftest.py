import os
import signal
import sys
from pathlib import Path

import pytest
import torch

import ascent.plots

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
torch.set_num_threads(1)
# and one for every process the tests start: the two workers keep both cores busy, and a second
# thread then only contends (a 10-update text run, torch's default of every core: 28 s beside other
# load, against 18 s with one thread). A run's own torch_threads still applies where it sets one.
os.environ.setdefault("OMP_NUM_THREADS", "1")
# Runs trained inside a test worker draw their curves.png in that worker, as a multi-seed worker
# does: matplotlib is imported once per worker, and the drawing stays on the worker's own core
# (the other core runs the other worker). Every `ascent` subprocess the tests start (the CLI and
# docs tests) still draws through its helper process.
ascent.plots.BACKGROUND = False
# The Ctrl-C tests need SIGINT as an interactive shell leaves it: a suite started in the background
# of a shell without job control (`make test &` in a script) inherits it ignored, and then neither
# this process nor the scripts it starts would see a KeyboardInterrupt.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture
def cli_env():
    """Environment for `ascent` subprocesses: tests/ importable for the user-env module tests."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "tests"), env.get("PYTHONPATH", "")])
    return env


@pytest.fixture
def prewarmed():
    """A server that forks each command from a process with torch imported (tests/prewarmed.py);
    one per test worker (while the worker's environment holds), for the docs and CLI tests' many
    short commands."""
    from prewarmed import Prewarmed

    return Prewarmed.shared()


def ascent_bin() -> str:
    """The ``ascent`` command for a test to run and wait for: a shim that has this worker's
    prewarmed server fork the command (tests/prewarmed.py: a process of its own, as from a new
    interpreter, without its ~3 s import of torch; most of the CLI tests' time was that import)."""
    from prewarmed import Prewarmed

    return str(Prewarmed.shared().bin / "ascent")


def real_ascent_bin() -> str:
    """The ``ascent`` script itself, for a test that signals the process it starts: a signal to the
    shim would not reach a command the server runs."""
    return str(Path(sys.executable).parent / "ascent")


def _shares_module_state(item: pytest.Item) -> bool:
    """Whether the test uses a fixture that lives for its whole module (a Ray cluster, a trained
    run): such tests must run on one xdist worker, so the fixture starts once."""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:  # not a plain function test: keep it with its file, to be safe
        return True
    for name in item.fixturenames:  # type: ignore[attr-defined]
        defs = info.name2fixturedefs.get(name)
        if defs and defs[-1].scope in ("module", "package", "class"):
            return True
    return False


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Tests that share a module fixture stay together on one worker; every other test is its own
    unit of work, free to run on either. xdist hands out the shared groups first (the most tests
    first), then the single tests in collection order, so the docs pages, the longest single tests
    (each a chain of real subprocesses), come first among those and do not end the run alone."""
    for item in items:
        if _shares_module_state(item):
            item.add_marker(pytest.mark.xdist_group(item.path.name))
    items.sort(key=lambda item: item.path.name != "test_docs.py")  # stable: the rest keep their order
