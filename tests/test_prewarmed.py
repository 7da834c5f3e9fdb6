"""The tests' prewarmed commands (tests/prewarmed.py) behave as new processes would: their own
argv, directory, environment, streams, exit status and random seeds, and nothing left over from the
command before. Where a command's import-time environment differs from the server's, a real
interpreter runs it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from prewarmed import Prewarmed


def _run(server: Prewarmed, cmd: list[str], cwd: Path, **extra: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, PATH=os.pathsep.join([str(server.bin), str(Path(sys.executable).parent),
                                                 os.environ.get("PATH", "")]), **extra)
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=120)


def test_each_command_is_a_process_of_its_own(prewarmed: Prewarmed, tmp_path: Path) -> None:
    probe = ("import os, random, sys; print(__name__, sys.argv, os.getcwd(), os.environ['PROBE'], sys.path[0] == '',"
             " 'torch' in sys.modules, 'colorsys' in sys.modules, random.random()); import colorsys")
    first = _run(prewarmed, ["python", "-c", probe, "an-arg"], tmp_path, PROBE="one").stdout.split()
    second = _run(prewarmed, ["python", "-c", probe], tmp_path, PROBE="two").stdout.split()
    assert first[:8] == ["__main__", "['-c',", "'an-arg']", str(tmp_path), "one", "True", "True", "False"]
    assert second[:7] == ["__main__", "['-c']", str(tmp_path), "two", "True", "True", "False"]  # no colorsys left
    assert first[8] != second[7]  # seeded anew, as a new interpreter is


def test_streams_and_exit_statuses_are_the_commands(prewarmed: Prewarmed, tmp_path: Path) -> None:
    piped = _run(prewarmed, ["bash", "-c", "echo hello | python -c 'import sys; print(sys.stdin.read().upper())'"],
                 tmp_path)
    assert piped.returncode == 0 and piped.stdout == "HELLO\n\n"
    assert _run(prewarmed, ["python", "-c", "raise SystemExit(3)"], tmp_path).returncode == 3
    failed = _run(prewarmed, ["python", "-c", "1 / 0"], tmp_path)
    assert failed.returncode == 1 and failed.stderr.splitlines()[-1] == "ZeroDivisionError: division by zero"
    assert 'File "<string>", line 1' in failed.stderr and "prewarmed" not in failed.stderr  # the block's frames only
    killed = _run(prewarmed, ["bash", "-c", "python -c 'import os, signal; os.kill(os.getpid(), signal.SIGKILL)'"],
                  tmp_path)
    assert killed.returncode == 128 + 9
    version = _run(prewarmed, ["ascent", "--version"], tmp_path)
    assert version.returncode == 0 and version.stdout.startswith("ascent ")
    bad = _run(prewarmed, ["ascent", "train", "ppo", "CartPole-v1", "--set", "nonsense"], tmp_path)
    assert bad.returncode == 2 and bad.stderr.startswith("error: --set expects key=value")


def test_a_different_import_time_environment_gets_a_real_interpreter(prewarmed: Prewarmed, tmp_path: Path) -> None:
    probe = "import sys; print('torch' in sys.modules)"
    assert _run(prewarmed, ["python", "-c", probe], tmp_path).stdout == "True\n"  # forked from the server
    assert _run(prewarmed, ["python", "-c", probe], tmp_path, OMP_NUM_THREADS="3").stdout == "False\n"
    assert _run(prewarmed, ["python", "-m", "this"], tmp_path).stdout.startswith("The Zen of Python")  # other forms


def test_a_worker_whose_environment_moved_gets_a_server_of_that_environment(monkeypatch, tmp_path: Path) -> None:
    before = Prewarmed.shared()
    monkeypatch.setenv("PYTHONBREAKPOINT", "0")  # as ray.init leaves it in the test worker
    after = Prewarmed.shared()
    assert after is not before and before.proc.poll() is not None  # the old one is stopped
    assert _run(after, ["python", "-c", "import sys; print('torch' in sys.modules)"], tmp_path).stdout == "True\n"


def test_pythonpath_entries_sit_where_a_new_interpreter_puts_them(prewarmed: Prewarmed, tmp_path: Path) -> None:
    """A command's own PYTHONPATH is followed in the fork (the CLI tests' user-env modules), in a new
    interpreter's order; one that would shadow a module the server imported runs in a new one."""
    probe = "import sys, mymod; print(sys.path[1:3], mymod.WHERE, 'torch' in sys.modules)"
    first, second = tmp_path / "first", tmp_path / "second"
    for folder in (first, second):
        folder.mkdir()
        (folder / "mymod.py").write_text(f"WHERE = {folder.name!r}\n")
        (folder / "numpy.txt").write_text("data, not a module\n")
    both = os.pathsep.join([str(first), "second"])  # a relative entry is the command's directory's
    forked = _run(prewarmed, ["python", "-c", probe], tmp_path, PYTHONPATH=both)
    assert forked.stdout == f"{[str(first), str(second)]} first True\n", forked.stderr
    fresh = subprocess.run([sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True,
                           env=dict(os.environ, PYTHONPATH=both))
    assert fresh.stdout == forked.stdout.replace("True", "False")  # the same path, from a real interpreter
    (second / "numpy").mkdir()  # a numpy of its own: only a new interpreter would import it
    (second / "numpy" / "__init__.py").write_text("MINE = True\n")
    shadowed = _run(prewarmed, ["python", "-c", "import numpy, sys; print(numpy.MINE, 'torch' in sys.modules)"],
                    tmp_path, PYTHONPATH=both)
    assert shadowed.stdout == "True False\n", shadowed.stderr
