"""Dict observations of images and vectors (a robot's cameras and its joint angles), as SB3's
``MultiInputPolicy`` takes them: each image goes to a CNN of its own, the rest to the MLP beside
their features.

Each observation becomes one flat float32 row: the images' pixels first, in the Dict's key order
and each in its own layout (as an image env's rows are), then the other entries flattened by
Gymnasium's ``flatten`` (in its sorted key order, Discrete parts one-hot). The policy's encoder
splits the row at the same places (``ImageEncoder(more=..., extra=...)``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["is_image", "image_keys", "ImageFirst", "image_first_row", "image_first_space", "flatten_row"]


def is_image(space: gym.Space) -> bool:
    """A uint8 Box of 2 or 3 dimensions (H x W, H x W x C or C x H x W), as SB3 treats images, or a
    bool Box of 3 (binary feature planes, as MinAtar's 10 x 10 x C frames)."""
    if not isinstance(space, gym.spaces.Box):
        return False
    return (space.dtype == np.uint8 and len(space.shape) in (2, 3)) or (space.dtype == np.bool_ and len(space.shape) == 3)


def image_keys(space: gym.Space) -> tuple[str, ...] | None:
    """The keys of a Dict space's image entries, in its order, where it has any (its other entries
    vectors of any flattenable space); None for any other space."""
    if not isinstance(space, gym.spaces.Dict):
        return None
    images = tuple(k for k, s in space.spaces.items() if is_image(s))
    return images or None


def _rest(space: gym.spaces.Dict, keys: Sequence[str]) -> gym.spaces.Dict:
    return gym.spaces.Dict({k: s for k, s in space.spaces.items() if k not in keys})


def image_first_row(space: gym.spaces.Dict, keys: Sequence[str], obs: dict) -> np.ndarray:
    """One Dict observation as its flat row: the images' pixels, then the other entries flattened."""
    rest = _rest(space, keys)
    parts = [np.asarray(obs[k], dtype=np.float32).reshape(-1) for k in keys]
    if rest.spaces:
        parts.append(np.asarray(gym.spaces.flatten(rest, {k: obs[k] for k in rest.spaces}), dtype=np.float32))
    return np.concatenate(parts)


def image_first_space(space: gym.spaces.Dict, keys: Sequence[str]) -> gym.spaces.Box:
    """The float32 Box of ``image_first_row``'s rows."""
    bounds: list[tuple[np.ndarray, np.ndarray]] = []
    for k in keys:
        image = space.spaces[k]
        assert isinstance(image, gym.spaces.Box)
        bounds.append((np.asarray(image.low, np.float32).reshape(-1), np.asarray(image.high, np.float32).reshape(-1)))
    rest = _rest(space, keys)
    if rest.spaces:
        flat = gym.spaces.flatten_space(rest)
        assert isinstance(flat, gym.spaces.Box)
        bounds.append((flat.low.astype(np.float32), flat.high.astype(np.float32)))
    return gym.spaces.Box(np.concatenate([lo for lo, _ in bounds]), np.concatenate([hi for _, hi in bounds]),
                          dtype=np.float32)


def flatten_row(space: gym.Space, keys: Sequence[str] | None, obs: Any) -> np.ndarray:
    """One observation of ``space`` as its flat float32 row: a Dict's images first where ``keys``
    names them (``image_first_row``), else Gymnasium's ``flatten``."""
    if keys and isinstance(space, gym.spaces.Dict):
        return image_first_row(space, keys, obs)
    return np.asarray(gym.spaces.flatten(space, obs), dtype=np.float32)


class ImageFirst(gym.ObservationWrapper):
    """The env's Dict observations as ``image_first_row`` rows."""

    def __init__(self, env: gym.Env, keys: Sequence[str]) -> None:
        super().__init__(env)
        space = env.observation_space
        assert isinstance(space, gym.spaces.Dict)
        self.keys, self.dict_space = tuple(keys), space
        self.observation_space = image_first_space(space, self.keys)

    def observation(self, observation: Any) -> np.ndarray:
        return image_first_row(self.dict_space, self.keys, observation)
