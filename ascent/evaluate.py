"""Evaluating a policy: complete episodes on a fresh batched env, stochastic or deterministic."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ascent.envs import make_env
from ascent.policy import ActorCritic

__all__ = ["evaluate", "run_episodes"]


@torch.no_grad()
def run_episodes(
    policy: ActorCritic, env_id: str, episodes: int, *, seed: int = 10_000, deterministic: bool = False,
    num_envs: int | None = None, backend: str = "gymnasium",
) -> list[float]:
    """Returns of exactly ``episodes`` episodes: each env's first episode, in rounds of envs.

    Counting only each env's first episode avoids the bias towards short episodes that taking
    whichever episodes finish first would have."""
    per_round = min(num_envs or 32, episodes)
    env = make_env(env_id, per_round, backend=backend)
    returns: list[float] = []
    try:
        obs = env.reset(seed=seed)
        while len(returns) < episodes:
            acc = np.zeros(per_round)
            open_ = np.ones(per_round, dtype=bool)
            open_[: max(per_round - (episodes - len(returns)), 0)] = False  # last round may need fewer
            while open_.any():
                action = policy.act(obs, deterministic=deterministic)
                step = env.step(action)
                acc += step.reward.cpu().numpy()
                done = (step.terminated | step.truncated).cpu().numpy()
                for i in np.flatnonzero(done & open_):
                    returns.append(float(acc[i]))
                open_ &= ~done
                obs = step.obs
            obs = env.reset()
    finally:
        env.close()
    return returns


def evaluate(agent_or_run: Any, episodes: int = 20, deterministic: bool = False, seed: int = 10_000) -> dict[str, Any]:
    """``{"mean_return", "std_return", "episodes", "returns"}`` for a run directory or loaded Agent."""
    from ascent.agent import Agent, load

    agent = agent_or_run if isinstance(agent_or_run, Agent) else load(agent_or_run)
    returns = run_episodes(agent.policy, agent.env_id, episodes, seed=seed, deterministic=deterministic)
    return {
        "env_id": agent.env_id,
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "episodes": len(returns),
        "deterministic": deterministic,
        "returns": returns,
    }
