"""Dict observations of one image and vectors (a robot's camera and its joint angles), as SB3's
``MultiInputPolicy`` takes them: the image goes to the CNN, the rest to the MLP beside its features.

Each observation becomes one flat float32 row, the image's pixels first (in the image's own
layout, as an image env's rows are) and then the other entries flattened by Gymnasium's
``flatten`` (in its sorted key order, Discrete parts one-hot). The policy's encoder splits the row
at the same place (``ImageEncoder(extra=...)``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["image_key", "ImageFirst", "image_first_row", "image_first_space"]


def image_key(space: gym.Space, is_image: Any) -> str | None:
    """The key of a Dict space's one image entry, where its other entries are all vectors (of any
    flattenable space); None for any other space. ``is_image`` tells an image space."""
    if not isinstance(space, gym.spaces.Dict):
        return None
    images = [k for k, s in space.spaces.items() if is_image(s)]
    return images[0] if len(images) == 1 and len(space.spaces) > 1 else None


def _rest(space: gym.spaces.Dict, key: str) -> gym.spaces.Dict:
    return gym.spaces.Dict({k: s for k, s in space.spaces.items() if k != key})


def image_first_row(space: gym.spaces.Dict, key: str, obs: dict) -> np.ndarray:
    """One Dict observation as its flat row: the image's pixels, then the other entries flattened."""
    rest = _rest(space, key)
    pixels = np.asarray(obs[key], dtype=np.float32).reshape(-1)
    others = np.asarray(gym.spaces.flatten(rest, {k: obs[k] for k in rest.spaces}), dtype=np.float32)
    return np.concatenate([pixels, others])


def image_first_space(space: gym.spaces.Dict, key: str) -> gym.spaces.Box:
    """The float32 Box of ``image_first_row``'s rows."""
    rest = gym.spaces.flatten_space(_rest(space, key))
    image = space.spaces[key]
    assert isinstance(image, gym.spaces.Box) and isinstance(rest, gym.spaces.Box)
    low = np.concatenate([np.asarray(image.low, np.float32).reshape(-1), rest.low.astype(np.float32)])
    high = np.concatenate([np.asarray(image.high, np.float32).reshape(-1), rest.high.astype(np.float32)])
    return gym.spaces.Box(low, high, dtype=np.float32)


class ImageFirst(gym.ObservationWrapper):
    """The env's Dict observations as ``image_first_row`` rows."""

    def __init__(self, env: gym.Env, key: str) -> None:
        super().__init__(env)
        space = env.observation_space
        assert isinstance(space, gym.spaces.Dict)
        self.key, self.dict_space = key, space
        self.observation_space = image_first_space(space, key)

    def observation(self, observation: Any) -> np.ndarray:
        return image_first_row(self.dict_space, self.key, observation)
