"""The env ids ascent knows: those it registers with Gymnasium (its small test and teaching envs,
``ascent/...``), and which ids name Atari games.

Entry points are strings, so registering imports neither torch nor the envs' module: ``import
ascent`` makes ``gym.make("ascent/PixelCue-v0")`` work at the cost of importing Gymnasium alone.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

__all__ = ["register", "is_atari"]


def is_atari(env_id: str) -> bool:
    """Whether ``env_id`` names an Atari game that gets the standard preprocessing."""
    name = env_id.split(":", 1)[-1]
    return name.startswith("ALE/") or name.endswith("NoFrameskip-v4")


# (id, entry point, episode limit, further gym.register arguments)
_TOYS: tuple[tuple[str, str, int | None, dict[str, Any]], ...] = (
    ("ascent/TabularMDP-v0", "ascent.envs.toy:TabularMDP", 3, {}),
    # a larger one: 5 states, 3 actions, horizon 5
    ("ascent/TabularMDP-5x3-v0", "ascent.envs.toy:TabularMDP", 5,
     {"kwargs": {"num_states": 5, "num_actions": 3, "horizon": 5, "mdp_seed": 1}}),
    ("ascent/Target1D-v0", "ascent.envs.toy:Target1D", None, {}),
    ("ascent/Endless-v0", "ascent.envs.toy:Endless", 20, {}),
    ("ascent/BitCopy-v0", "ascent.envs.toy:BitCopy", None, {}),
    ("ascent/DigitMatch-v0", "ascent.envs.toy:DigitMatch", None, {}),
    ("ascent/DictCue-v0", "ascent.envs.toy:CueObs", None, {}),
    ("ascent/TupleCue-v0", "ascent.envs.toy:CueObs", None, {"kwargs": {"container": "tuple"}}),
    ("ascent/PixelCue-v0", "ascent.envs.toy:PixelCue", None, {}),
    ("ascent/CameraCue-v0", "ascent.envs.toy:CameraCue", None, {}),
    ("ascent/MaskedPick-v0", "ascent.envs.toy:MaskedPick", None, {}),
    ("ascent/Recall-v0", "ascent.envs.toy:Recall", None, {}),
    ("ascent/SlowCartPole-v1", "ascent.envs.toy:SlowCartPole", 500, {"reward_threshold": 475.0}),
)


def register() -> None:
    """Register each ``ascent/...`` id once (a second call, or a user's own id of the same name, is left as it is)."""
    for name, entry, steps, more in _TOYS:
        if name not in gym.registry:
            gym.register(name, entry_point=entry, max_episode_steps=steps, **more)
