"""ascent: policy-gradient reinforcement learning done right, on PyTorch and Gymnasium.

    import ascent
    run = ascent.train("reinforce", "CartPole-v1", seed=0)
    agent = ascent.load(run.run_dir)
    action = agent.act(obs, deterministic=True)
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

# The public names are imported on first use (PEP 562): ``import ascent`` alone costs no torch
# import, so tools that only read run files (the background curve drawer, ``ascent plot``) start fast.
_LAZY = {
    "train": "ascent.train", "RunResult": "ascent.train", "load": "ascent.agent", "Agent": "ascent.agent",
    "evaluate": "ascent.evaluate", "make_config": "ascent.config", "ReinforceConfig": "ascent.config",
    "A2CConfig": "ascent.config", "PPOConfig": "ascent.config", "TRPOConfig": "ascent.config",
}

from ascent.errors import AscentError  # noqa: E402


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'ascent' has no attribute {name!r}")


if TYPE_CHECKING:
    from ascent.agent import Agent, load
    from ascent.config import A2CConfig, PPOConfig, ReinforceConfig, TRPOConfig, make_config
    from ascent.evaluate import evaluate
    from ascent.train import RunResult, train

__all__ = [
    "train",
    "load",
    "evaluate",
    "Agent",
    "RunResult",
    "make_config",
    "ReinforceConfig",
    "A2CConfig",
    "PPOConfig",
    "TRPOConfig",
    "AscentError",
    "__version__",
]
