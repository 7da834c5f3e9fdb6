"""Every algorithm on every kind of space and observation ascent takes, a few updates each: it
trains, evaluates, and its loaded agent acts, from make_env()'s env, with an action of the env's
space. Learning is tested elsewhere; this is the matrix where a combination no other test reaches
breaks (TRPO on a CNN's channels-last gradients, or on a MultiDiscrete policy's KL, did)."""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import ascent

ENVS = [
    ("ascent/BitCopy-v0", {}),  # MultiBinary actions
    ("ascent/DigitMatch-v0", {"env_kwargs": {"start": (1, 2)}}),  # MultiDiscrete, shifted
    ("ascent/DictCue-v0", {}),  # Dict observations, flattened
    ("ascent/TupleCue-v0", {}),
    ("ascent/PixelCue-v0", {}),  # an image, the CNN
    ("ascent/CameraCue-v0", {"env_kwargs": {"masked": True}}),  # a camera, a vector and a mask in one Dict
    ("ascent/CameraCue-v0", {"env_kwargs": {"cameras": 2}}),  # two cameras, a CNN each
    ("ascent/MaskedPick-v0", {"env_kwargs": {"nvec": (3, 3)}}),  # a masked MultiDiscrete
    ("ascent/MaskedPick-v0", {"env_kwargs": {"pixels": True, "mask_in": "observation"}}),  # masked pixels
    ("ascent/MaskedPick-v0", {"normalize_obs": True, "env_kwargs": {"mask_in": "method"}}),
    ("ascent/Recall-v0", {"frame_stack": 2, "env_kwargs": {"pixels": "CHW"}}),  # an image stack
    ("ascent/MaskedPick-v0", {"frame_stack": 2, "env_kwargs": {"pixels": True}}),  # an image stack, then its mask
    ("ascent/Target1D-v0", {"normalize_obs": True}),  # Box actions
]


@pytest.mark.parametrize("algo", ["reinforce", "a2c", "ppo", "trpo"])
@pytest.mark.parametrize(("env_id", "sets"), ENVS, ids=[f"{e}-{i}" for i, (e, _) in enumerate(ENVS)])
def test_every_algorithm_trains_evaluates_and_acts_on_every_kind_of_space(algo: str, env_id: str, sets: dict,
                                                                           tmp_path: Path) -> None:
    budget = {"episodes": 16} if algo == "reinforce" else {"steps": 256}
    if algo != "reinforce":
        sets = {**sets, "num_envs": 2, "num_steps": 64, **({"minibatch_size": 64} if algo in ("ppo", "trpo") else {})}
    run = ascent.train(algo, env_id, out=tmp_path / "r", progress=False, overrides=sets, preset=None, **budget)
    assert math.isfinite(ascent.evaluate(run.run_dir, episodes=2)["mean_return"])
    agent = ascent.load(run.run_dir)
    env = agent.make_env()
    try:
        obs, info = env.reset(seed=0)
        action = agent.act(obs, deterministic=True)
        space = env.action_space
        action = np.asarray(action).astype(space.dtype).reshape(space.shape)
        if isinstance(space, gym.spaces.Box):  # act() gives the Gaussian's sample unclipped, as envs clip it
            action = np.clip(action, space.low, space.high)
        assert space.contains(action)
    finally:
        env.close()
