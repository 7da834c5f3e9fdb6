"""The tutorial's example runs as written and does what the page says it does."""

import os
import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parent.parent / "docs" / "examples"


def test_own_env_tutorial_example_reaches_the_goal(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(EXAMPLES))
    p = subprocess.run([sys.executable, str(EXAMPLES / "train_corridor.py")], cwd=tmp_path, env=env,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert float(p.stdout.strip().splitlines()[-1]) == 1.0
    assert (tmp_path / "runs" / "corridor" / "model.safetensors").exists()
