"""What the throughput benchmarks time, the same way for each: training steps per second of a
whole ``ascent.train()`` call (start-up, final checkpoint and figure included) and of a whole SB3
``learn()`` call."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import ascent


def ascent_rate(algo: str, env_id: str, steps: int, **train: Any) -> float:
    """Env steps per second of ``ascent.train(algo, env_id, steps=steps, **train)``, in a scratch run directory."""
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        ascent.train(algo, env_id, steps=steps, out=Path(tmp) / "run", progress=False, target=None, **train)
        return steps / (time.perf_counter() - start)


def sb3_rate(model: Any, steps: int) -> float:
    """Env steps per second of ``model.learn(total_timesteps=steps)``; closes the model's env."""
    start = time.perf_counter()
    model.learn(total_timesteps=steps)
    rate = model.num_timesteps / (time.perf_counter() - start)
    model.get_env().close()
    return rate
