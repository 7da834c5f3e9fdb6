"""Small environments with known answers, registered with Gymnasium under the ``ascent/`` namespace.

- ``ascent/TabularMDP-v0``: a few states and actions, one-hot observations, a fixed horizon;
  ``exact_objective`` computes J(theta) by dynamic programming, so autograd gives the exact
  policy gradient to test estimators against.
- ``ascent/Target1D-v0``: one-step continuous control; observe s ~ U(-1, 1), reward -(a - s)^2.
- ``ascent/Endless-v0``: reward 1 every step, never terminates, cut by a time limit; the true
  value is 1 / (1 - gamma) everywhere, which a critic only learns if truncation bootstraps.

One-step tasks for the richer spaces, each solved at return 1 and a coin flip's worth below:
- ``ascent/BitCopy-v0``: MultiBinary(4) actions; copy the observed bits (reward = share copied).
- ``ascent/DigitMatch-v0``: MultiDiscrete([3, 3]) actions; name the two observed digits (``start``
  shifts the actions' values).
- ``ascent/DictCue-v0`` / ``ascent/TupleCue-v0``: a Dict (Tuple) observation of a Discrete(3)
  cue and a distracting Box; Discrete(3) actions, reward 1 for naming the cue.
- ``ascent/PixelCue-v0``: a 10x10 uint8 image with one bright 2x2 square; Discrete(2) actions,
  reward 1 for naming the half it is in.
- ``ascent/CameraCue-v0``: a Dict of that image (``camera``) and a bit (``flip``): name the half,
  or the other one where the bit is set (a CNN over the image and the bit beside its features).

A memory task:
- ``ascent/Recall-v0``: see a cue (one of 3), then name it one step later, when it is gone;
  reward 1 for the right name. A policy that sees one observation scores a third; one that sees
  two (``frame_stack = 2``) can score 1. ``pixels`` makes the observations images.

With an action mask (``ascent.envs.masks``):
- ``ascent/MaskedPick-v0``: 8 steps, each allowing a random half of 6 actions (at least one);
  reward 1 for the lowest allowed action, 0 for another allowed one, and an action the mask
  forbids is an error, as an illegal move is in a game engine. Optimal return 8. ``mask_in``
  gives the mask in ``info`` (the default), by an ``action_masks()`` method, or in a Dict
  observation; ``nvec=(3, 3)`` makes the actions MultiDiscrete, scored per component; and
  ``pixels=True`` makes the observation a 10x10 uint8 image of noise (a board's planes, for the CNN).
"""

from __future__ import annotations

import copy
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch

__all__ = ["TabularMDP", "Target1D", "Endless", "BitCopy", "DigitMatch", "CueObs", "PixelCue", "CameraCue", "MaskedPick",
           "Recall",
           "exact_objective"]


class TabularMDP(gym.Env):
    """Random but fixed (by ``mdp_seed``) transitions P[s, a, s'] and rewards R[s, a]."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, num_states: int = 3, num_actions: int = 2, horizon: int = 3, mdp_seed: int = 0) -> None:
        rng = np.random.default_rng(mdp_seed)
        self.P = rng.dirichlet(np.ones(num_states), size=(num_states, num_actions))
        self.R = rng.uniform(-1.0, 1.0, size=(num_states, num_actions))
        self.init = np.full(num_states, 1.0 / num_states)
        self.horizon = horizon
        self.observation_space = gym.spaces.Box(0.0, 1.0, (num_states,), np.float32)
        self.action_space = gym.spaces.Discrete(num_actions)
        self._s = 0

    def _obs(self) -> np.ndarray:
        o = np.zeros(self.P.shape[0], np.float32)
        o[self._s] = 1.0
        return o

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._s = int(self.np_random.choice(len(self.init), p=self.init))
        return self._obs(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        r = float(self.R[self._s, int(action)])
        self._s = int(self.np_random.choice(self.P.shape[2], p=self.P[self._s, int(action)]))
        return self._obs(), r, False, False, {}


def exact_objective(env: TabularMDP, probs: torch.Tensor, gamma: float = 1.0) -> torch.Tensor:
    """J = E[sum_t gamma^t r_t] over the horizon, for action probabilities ``probs[s, a]``
    (differentiable: its autograd gradient is the exact policy gradient)."""
    P = torch.as_tensor(env.P, dtype=probs.dtype)
    R = torch.as_tensor(env.R, dtype=probs.dtype)
    d = torch.as_tensor(env.init, dtype=probs.dtype)
    J = torch.zeros((), dtype=probs.dtype)
    for t in range(env.horizon):
        joint = d[:, None] * probs  # [S, A] state-action occupancy at step t
        J = J + gamma**t * (joint * R).sum()
        d = torch.einsum("sa,sat->t", joint, P)
    return J


class Target1D(gym.Env):
    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.action_space = gym.spaces.Box(-2.0, 2.0, (1,), np.float32)
        self._s = np.zeros(1, np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._s = self.np_random.uniform(-1.0, 1.0, size=1).astype(np.float32)
        return self._s.copy(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        r = -float((np.asarray(action, dtype=np.float64).reshape(-1)[0] - self._s[0]) ** 2)
        return self._s.copy(), r, True, False, {}


class Endless(gym.Env):
    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        return np.zeros(2, np.float32), 1.0, False, False, {}


class _OneStep(gym.Env):
    """A contextual bandit: draw a context, score one action, end the episode."""

    metadata: dict[str, Any] = {"render_modes": []}

    def _draw(self) -> Any:
        raise NotImplementedError

    def _score(self, action: Any) -> float:
        raise NotImplementedError

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        self._obs = self._draw()
        return self._obs, {}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        # The episode is over; the final observation is a copy so no caller shares its buffer.
        return copy.deepcopy(self._obs), self._score(action), True, False, {}


class BitCopy(_OneStep):
    def __init__(self, bits: int = 4) -> None:
        self.observation_space = gym.spaces.Box(0.0, 1.0, (bits,), np.float32)
        self.action_space = gym.spaces.MultiBinary(bits)

    def _draw(self) -> np.ndarray:
        return self.np_random.integers(0, 2, self.observation_space.shape).astype(np.float32)

    def _score(self, action: Any) -> float:
        return float(np.mean(np.asarray(action).reshape(-1) == self._obs))


class DigitMatch(_OneStep):
    """Name both digits shown one-hot; ``start`` shifts each component's action values, as
    ``MultiDiscrete(nvec, start=...)`` does, and an action outside the space is an error."""

    def __init__(self, start: tuple[int, int] = (0, 0)) -> None:
        self.observation_space = gym.spaces.Box(0.0, 1.0, (6,), np.float32)
        self.start = np.asarray(start, dtype=np.int64)
        self.action_space = gym.spaces.MultiDiscrete([3, 3], start=self.start)

    def _draw(self) -> np.ndarray:
        self._digits = self.np_random.integers(0, 3, 2)
        obs = np.zeros(6, np.float32)
        obs[self._digits[0]] = obs[3 + self._digits[1]] = 1.0
        return obs

    def _score(self, action: Any) -> float:
        if not self.action_space.contains(np.asarray(action, dtype=np.int64)):
            raise ValueError(f"action {action} is not in {self.action_space}")
        return float(np.mean(np.asarray(action).reshape(-1) - self.start == self._digits))


class CueObs(_OneStep):
    """Repeat the cue; ``start`` shifts the action values (``Discrete(3, start=...)``), and an
    action outside the space is an error."""

    def __init__(self, container: str = "dict", start: int = 0) -> None:
        cue, noise = gym.spaces.Discrete(3), gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.container, self.start = container, start
        self.observation_space = (gym.spaces.Dict({"cue": cue, "noise": noise}) if container == "dict"
                                  else gym.spaces.Tuple((cue, noise)))
        self.action_space = gym.spaces.Discrete(3, start=start)

    def _draw(self) -> Any:
        self._cue = int(self.np_random.integers(0, 3))
        noise = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        return {"cue": self._cue, "noise": noise} if self.container == "dict" else (self._cue, noise)

    def _score(self, action: Any) -> float:
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r} is not in {self.action_space}")
        return float(int(action) - self.start == self._cue)


class Recall(gym.Env):
    """The cue one-hot with a 0, then zeros with a 1 (the cue is gone): name the cue then.

    ``pixels`` ("HWC", "CHW" or "HW") makes each observation a 9 x 9 uint8 image in that layout
    instead: the cue a bright band in one of three column thirds, then a black frame."""

    metadata: dict[str, Any] = {"render_modes": []}
    _SHAPES = {"HWC": (9, 9, 1), "CHW": (1, 9, 9), "HW": (9, 9)}

    def __init__(self, pixels: str | None = None) -> None:
        if pixels is not None and pixels not in self._SHAPES:
            raise ValueError(f"pixels={pixels!r} must be one of {sorted(self._SHAPES)}")
        self.pixels = pixels
        if pixels is None:
            self.observation_space: gym.spaces.Box = gym.spaces.Box(0.0, 1.0, (4,), np.float32)
        else:
            self.observation_space = gym.spaces.Box(0, 255, self._SHAPES[pixels], np.uint8)
        self.action_space = gym.spaces.Discrete(3)
        self._cue, self._t = 0, 0

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._cue, self._t = int(self.np_random.integers(3)), 0
        if self.pixels is not None:
            img = np.zeros((9, 9), np.uint8)
            img[:, 3 * self._cue:3 * self._cue + 3] = 255
            return img.reshape(self._SHAPES[self.pixels]), {}
        obs = np.zeros(4, np.float32)
        obs[self._cue] = 1.0
        return obs, {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict]:
        self._t += 1
        if self.pixels is not None:
            gone = np.zeros(self._SHAPES[self.pixels], np.uint8)
        else:
            gone = np.array([0.0, 0.0, 0.0, 1.0], np.float32)
        if self._t == 1:
            return gone, 0.0, False, False, {}
        return gone, float(int(action) == self._cue), True, False, {}


class MaskedPick(gym.Env):
    """Pick the lowest allowed action, ``horizon`` times; see the module's docstring."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, mask_in: str = "info", nvec: tuple[int, ...] = (6,), horizon: int = 8,
                 pixels: bool = False) -> None:
        if mask_in not in ("info", "method", "observation"):
            raise ValueError(f"mask_in={mask_in!r}: use 'info', 'method' or 'observation'")
        self.mask_in, self.nvec, self.horizon = mask_in, tuple(int(k) for k in nvec), horizon
        self.action_space = (gym.spaces.Discrete(self.nvec[0]) if len(self.nvec) == 1
                             else gym.spaces.MultiDiscrete(list(self.nvec)))
        # nothing to read but the mask
        self.pixels = pixels
        noise = gym.spaces.Box(0, 255, (10, 10, 1), np.uint8) if pixels else gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = (gym.spaces.Dict({"noise": noise, "action_mask": gym.spaces.MultiBinary(sum(self.nvec))})
                                  if mask_in == "observation" else noise)
        self._t = 0
        if mask_in == "method":  # the method exists only where the mask is to be read through it
            self.action_masks = self._action_masks

    def _draw(self) -> None:
        parts = []
        for k in self.nvec:
            allowed = self.np_random.random(k) < 0.5
            allowed[self.np_random.integers(k)] = True
            parts.append(allowed.astype(np.int8))
        self._mask = parts

    def _action_masks(self) -> Any:
        return self._mask[0] if len(self.nvec) == 1 else tuple(self._mask)

    def _out(self) -> tuple[Any, dict]:
        noise = (self.np_random.integers(0, 256, (10, 10, 1)).astype(np.uint8) if self.pixels
                 else self.np_random.uniform(-1, 1, 2).astype(np.float32))
        flat = np.concatenate(self._mask)
        obs = {"noise": noise, "action_mask": flat} if self.mask_in == "observation" else noise
        return obs, ({"action_mask": flat} if self.mask_in == "info" else {})

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict]:
        super().reset(seed=seed)
        self._t = 0
        self._draw()
        return self._out()

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        choices = np.asarray(action, dtype=np.int64).reshape(-1)
        score = 0.0
        for k, (a, allowed) in enumerate(zip(choices, self._mask)):
            if not allowed[a]:
                raise ValueError(f"action {a} (component {k}) is not allowed here: its mask is {allowed.tolist()}")
            score += float(a == int(np.flatnonzero(allowed)[0]))
        self._t += 1
        self._draw()
        obs, info = self._out()
        return obs, score / len(self.nvec), self._t >= self.horizon, False, info


class PixelCue(_OneStep):
    def __init__(self, size: int = 10) -> None:
        self.size = size
        self.observation_space = gym.spaces.Box(0, 255, (size, size, 1), np.uint8)
        self.action_space = gym.spaces.Discrete(2)

    def _draw(self) -> np.ndarray:
        img = np.zeros((self.size, self.size, 1), np.uint8)
        self._right = int(self.np_random.integers(0, 2))
        half = self.size // 2
        x = int(self.np_random.integers(0, half - 1)) + half * self._right
        y = int(self.np_random.integers(0, self.size - 1))
        img[y:y + 2, x:x + 2] = 255
        return img

    def _score(self, action: Any) -> float:
        return float(int(action) == self._right)


class CameraCue(_OneStep):
    """A Dict of a camera (``PixelCue``'s 10x10 frame) and a ``flip`` bit: name the half the square
    is in, or the other half where the bit is set. Either entry alone scores a coin flip.
    ``cameras=2`` adds a second camera (``camera_2``) with a square of its own, and the answer is
    then the half of the square in the camera the bit points at (``camera`` at 0, ``camera_2`` at 1):
    without either camera a policy scores at most 0.75.
    ``masked`` adds an ``action_mask`` entry that allows both actions (the plumbing of a masked
    robot's observation, not a constraint)."""

    def __init__(self, masked: bool = False, cameras: int = 1) -> None:
        if cameras not in (1, 2):
            raise ValueError(f"cameras={cameras} must be 1 or 2")
        self._cameras = [PixelCue() for _ in range(cameras)]
        spaces: dict[str, gym.Space] = {"camera": self._cameras[0].observation_space,
                                        "flip": gym.spaces.Box(0.0, 1.0, (1,), np.float32)}
        if cameras == 2:
            spaces["camera_2"] = self._cameras[1].observation_space
        if masked:
            spaces["action_mask"] = gym.spaces.MultiBinary(2)
        self.masked = masked
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Discrete(2)

    def _draw(self) -> dict[str, np.ndarray]:
        obs: dict[str, np.ndarray] = {}
        for i, camera in enumerate(self._cameras):
            camera._np_random = self.np_random  # one generator for the frames and the bit
            obs["camera" if i == 0 else f"camera_{i + 1}"] = camera._draw()
        self._flip = int(self.np_random.integers(0, 2))
        obs["flip"] = np.array([self._flip], np.float32)
        if self.masked:
            obs["action_mask"] = np.ones(2, np.int8)
        return obs

    def _score(self, action: Any) -> float:
        if len(self._cameras) == 2:
            return float(int(action) == self._cameras[self._flip]._right)
        return float(int(action) == self._cameras[0]._right ^ self._flip)


class SlowCartPole(gym.Wrapper):
    """CartPole-v1 that sleeps ``delay`` seconds a step: a stand-in for an expensive simulator."""

    def __init__(self, delay: float = 0.001) -> None:
        from gymnasium.envs.classic_control.cartpole import CartPoleEnv

        super().__init__(CartPoleEnv())
        self.delay = delay

    def step(self, action: Any) -> Any:
        time.sleep(self.delay)
        return self.env.step(action)
