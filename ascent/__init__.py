"""ascent: policy-gradient reinforcement learning done right, on PyTorch and Gymnasium.

    import ascent
    run = ascent.train("reinforce", "CartPole-v1", seed=0)
    agent = ascent.load(run.run_dir)
    action = agent.act(obs, deterministic=True)
"""

from __future__ import annotations

__version__ = "0.1.0"

from ascent.agent import Agent, load  # noqa: E402
from ascent.config import A2CConfig, PPOConfig, ReinforceConfig, TRPOConfig, make_config  # noqa: E402
from ascent.errors import AscentError  # noqa: E402
from ascent.evaluate import evaluate  # noqa: E402
from ascent.train import RunResult, UpdateEvent, train  # noqa: E402

__all__ = [
    "train",
    "load",
    "evaluate",
    "Agent",
    "RunResult",
    "UpdateEvent",
    "make_config",
    "ReinforceConfig",
    "A2CConfig",
    "PPOConfig",
    "TRPOConfig",
    "AscentError",
    "__version__",
]
