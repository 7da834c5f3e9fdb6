"""Docs that cannot rot: every Python and shell block of the README and the tutorials runs here, as
written, in a fresh directory. Budgets are capped with ASCENT_MAX_STEPS (a documented switch for
smoke-testing scripts), so a block that trains for a million steps still runs in seconds; what is
checked is that each block runs and exits cleanly, and the tutorial's own example reaches its goal.

Each block is a new process, but one forked from a server that has already imported torch
(tests/prewarmed.py says how that stays a fresh process); the own-env tutorial's two tests below run
new interpreters end to end."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from prewarmed import Prewarmed

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "docs" / "examples"
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs" / "tutorials").glob("*.md"))]
BLOCK = re.compile(r"^```(python|sh|bash)\n(.*?)^```", re.S | re.M)
# lines a test must not run: installs (the test environment has them) and make (it would recurse)
SKIP = re.compile(r"^\s*(pip |python -m venv|make |\. \.venv|source )")
SNIPPET = re.compile(r'^--8<-- "(.+)"$', re.M)
# ASCENT_MAX_STEPS for the pages: one update of most presets (a run's start-up, an update, its files);
# a page whose example needs more names its cap here
STEP_CAP = 1000
STEP_CAPS = {"callbacks.md": 2048}  # its example evaluates every 2,048 steps and reads the first row


def _blocks(page: Path) -> list[tuple[str, str]]:
    text = page.read_text()
    out = []
    for kind, body in BLOCK.findall(text):
        body = SNIPPET.sub(lambda m: (ROOT / m.group(1)).read_text(), body)  # mkdocs' includes
        out.append(("python" if kind == "python" else "sh", body))
    return out


def _env(cap: int = STEP_CAP, shims: Path | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = os.pathsep.join([*([str(shims)] if shims else []), str(Path(sys.executable).parent),
                                   env.get("PATH", "")])
    env["ASCENT_MAX_STEPS"] = str(cap)
    env["MPLBACKEND"] = "Agg"
    return env


def _run_page(page: Path, cwd: Path, shims: Path) -> None:
    for i, (kind, body) in enumerate(_blocks(page)):
        first = body.splitlines()[0] if body.strip() else ""
        if kind == "python" and re.fullmatch(r"# [\w]+\.py", first):
            (cwd / first[2:]).write_text(body)  # a module the page asks you to save
            continue
        if kind == "python":
            cmd = [str(shims / "python"), "-c", body]
        else:
            lines = [line for line in body.splitlines() if line.strip() and not SKIP.match(line)
                     and not line.strip().startswith("#")]
            if not lines:
                continue
            cmd = ["bash", "-euo", "pipefail", "-c", "\n".join(lines)]
        p = subprocess.run(cmd, cwd=cwd, env=_env(STEP_CAPS.get(page.name, STEP_CAP), shims), capture_output=True,
                           text=True, timeout=600)
        assert p.returncode == 0, f"{page.name} block {i} ({kind}) failed:\n{body}\n--- stderr:\n{p.stderr[-3000:]}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_code_block_runs(page: Path, tmp_path: Path, prewarmed: Prewarmed) -> None:
    for example in EXAMPLES.glob("*.py"):  # the tutorials' files, beside the reader
        shutil.copy(example, tmp_path / example.name)
    _run_page(page, tmp_path, prewarmed.bin)


def test_own_env_tutorial_example_reaches_the_goal(tmp_path: Path) -> None:
    env = dict(os.environ, PYTHONPATH=str(EXAMPLES))
    p = subprocess.run([sys.executable, str(EXAMPLES / "train_corridor.py")], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert float(p.stdout.strip().splitlines()[-1]) == 1.0
    assert (tmp_path / "runs" / "corridor-py" / "model.safetensors").exists()


def test_own_env_tutorial_followed_literally_in_a_fresh_directory(tmp_path: Path) -> None:
    """corridor.py saved where the reader works, then the page's commands, with no PYTHONPATH."""
    shutil.copy(EXAMPLES / "corridor.py", tmp_path / "corridor.py")
    env = {k: v for k, v in _env().items() if k not in ("PYTHONPATH", "ASCENT_MAX_STEPS")}
    for cmd in (["ascent", "train", "ppo", "corridor:Corridor-v0", "--steps", "20000", "--out", "runs/corridor",
                 "--quiet"],
                ["ascent", "eval", "runs/corridor", "--episodes", "5", "--deterministic"],
                ["ascent", "export", "runs/corridor", "--format", "onnx", "-o", "corridor.onnx"],
                ["ascent", "train", "--resume", "runs/corridor", "--steps", "24000", "--quiet"]):
        p = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, (cmd, p.stderr)
    assert "mean return 1.00" in subprocess.run(
        ["ascent", "eval", "runs/corridor", "--episodes", "5", "--deterministic"], cwd=tmp_path, env=env,
        capture_output=True, text=True).stdout
