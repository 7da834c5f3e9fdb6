"""Frame stacking: each observation made of the last N, oldest first, for an env whose one
observation does not show the whole state (a velocity, a cue that has gone).

Vector observations stack along a new first axis (N x D, flattened to N * D by the vector env).
Images stack along their channel axis, as SB3's ``VecFrameStack`` and the Atari preprocessing do,
so that the CNN reads N frames as N times the channels: H x W x C frames give H x W x (N * C),
C x H x W ones (N * C) x H x W, and H x W ones H x W x N. Gymnasium's ``FrameStackObservation``
keeps the frames (it fills the stack with a reset's observation, and starts again at each episode).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["stack_frames", "stacked_image"]


def stack_frames(env: gym.Env, frames: int, image: dict[str, Any] | None = None) -> gym.Env:
    """``env`` with its last ``frames`` observations as one (``frames`` <= 1: ``env`` itself).
    ``image`` is the unstacked frame's description (``observation_layout``'s), None for vectors."""
    if frames <= 1:
        return env
    stacked = gym.wrappers.FrameStackObservation(env, frames)
    return stacked if image is None else _ChannelStack(stacked, image["layout"])


def stacked_image(image: dict[str, Any], frames: int) -> dict[str, Any]:
    """The image description of ``frames`` stacked frames: more channels, the same layout, so
    that a C x H x W stack whose channels now look like a width is still read as C x H x W."""
    shape = list(image["shape"])
    if len(shape) == 2:
        shape = [*shape, frames]
    elif image["layout"] == "CHW":
        shape[0] *= frames
    else:
        shape[-1] *= frames
    return {**image, "shape": shape}


class _ChannelStack(gym.ObservationWrapper):
    """``FrameStackObservation``'s N x frame array as one frame of N times the channels."""

    def __init__(self, env: gym.Env, layout: str) -> None:
        super().__init__(env)
        self.layout = layout
        space = env.observation_space
        assert isinstance(space, gym.spaces.Box)
        self.observation_space = gym.spaces.Box(self._join(space.low), self._join(space.high), dtype=space.dtype)  # type: ignore[arg-type]

    def _join(self, frames: np.ndarray) -> np.ndarray:
        if self.layout == "CHW":  # N x C x H x W: the channels are already the leading axes
            return frames.reshape(-1, *frames.shape[2:])
        # N x H x W (x C) to H x W x N (x C): at each pixel the frames' channels, oldest frame first
        moved = np.moveaxis(frames, 0, 2)
        return moved.reshape(*moved.shape[:2], -1)

    def observation(self, observation: Any) -> np.ndarray:
        return self._join(np.asarray(observation))
