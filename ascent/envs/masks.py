"""Action masks: the actions an env allows in a state, carried as the last columns of the flat
observation.

An env offers a mask in one of the three ways its users know:

- ``info["action_mask"]`` from ``reset`` and from every ``step`` (Gymnasium's Taxi),
- an ``action_masks()`` method (sb3-contrib's MaskablePPO convention),
- an ``"action_mask"`` entry of a Dict observation (PettingZoo's and RLlib's convention).

``ActionMaskObservation`` flattens the rest of the observation and appends the mask, 1 for an
allowed action and 0 for a masked one. An image (a board's planes) stays the image the policy's
CNN reads, the mask after its pixels. The vector envs, the rollout buffers, the checkpoints and
the Ray workers then carry the mask as they carry any observation, and the policy reads it back
from each row's last ``ActionSpec.param_dim`` columns (``ActionSpec.masked``). For a MultiDiscrete
action the mask is the components' masks one after another (sb3-contrib's layout), or a tuple of
them.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from ascent.envs.multi_input import flatten_row, image_first_space, image_keys
from ascent.errors import AscentError

__all__ = ["MASK_KEY", "SOURCES", "mask_source", "ActionMaskObservation", "mask_width", "check_mask", "trained_source"]

MASK_KEY = "action_mask"
# how each of ``mask_source``'s answers reads to a user
SOURCES = {"info": f"info['{MASK_KEY}']", "method": "its action_masks() method",
           "observation": f"its Dict observation's '{MASK_KEY}' entry"}


def mask_width(action_space: gym.Space) -> int:
    """Mask entries an action space takes: one per choice (a MultiDiscrete's summed), or 0 where
    masks do not apply (Box and MultiBinary actions)."""
    if isinstance(action_space, gym.spaces.Discrete):
        return int(action_space.n)
    if isinstance(action_space, gym.spaces.MultiDiscrete):
        return int(np.sum(action_space.nvec))
    return 0


def mask_source(env: gym.Env, may_reset: bool = True) -> str | None:
    """Where ``env`` offers its action mask: ``"observation"``, ``"method"`` or ``"info"``, or None.
    Only the last needs a ``reset`` to find out, which ``may_reset=False`` rules out."""
    space = env.observation_space
    if isinstance(space, gym.spaces.Dict) and MASK_KEY in space.spaces:
        return "observation"
    if callable(_method(env)):
        return "method"
    if may_reset:
        try:
            _, info = env.reset(seed=0)
        except Exception:  # noqa: BLE001 - the vector env's own reset names the env's error in one line
            return None
        if isinstance(info, dict) and MASK_KEY in info:
            return "info"
    return None


def _method(env: gym.Env) -> Any:
    try:
        return env.get_wrapper_attr("action_masks")
    except AttributeError:
        return None


def check_mask(mask: Any, nvec: tuple[int, ...], where: str, terminal: bool = False) -> np.ndarray:
    """``mask`` as float32 0/1 of length ``sum(nvec)`` (a flat array, or one per component);
    raises AscentError for a wrong shape, or for a state that is not terminal and allows no action
    (in some component). ``where`` names the mask: "of env X at step 3", "given to act()"."""
    width = sum(nvec)
    if len(nvec) == 1 and isinstance(mask, np.ndarray) and mask.shape == (width,) and mask.dtype.kind in "biuf":
        # the common case, once per env step: a Discrete's flat array (no concatenating, no offsets)
        flat = mask.astype(np.float32)
        if not terminal and not (flat > 0.5).any():
            raise _allows_nothing(where, "")
        return flat
    parts = mask if isinstance(mask, (tuple, list)) and len(nvec) > 1 and len(mask) == len(nvec) else (mask,)
    try:
        flat = np.concatenate([np.asarray(p).reshape(-1) for p in parts]).astype(np.float32)
    except (TypeError, ValueError):
        raise AscentError(f"the action mask {where} is not an array of 0/1 values ({mask!r})") from None
    if flat.shape != (width,):
        raise AscentError(f"the action mask {where} has {flat.size} entries, and the action space needs {width}, "
                          "one per action (a MultiDiscrete's components one after another)")
    if not terminal:
        offsets = np.cumsum((0, *nvec))
        for k in range(len(nvec)):
            if not (flat[offsets[k]:offsets[k + 1]] > 0.5).any():
                raise _allows_nothing(where, f" in action component {k}" if len(nvec) > 1 else "")
    return flat


def _allows_nothing(where: str, part: str) -> AscentError:
    return AscentError(f"the action mask {where} allows no action{part} in a state that is not terminal; "
                       "allow at least one action in every state an episode goes on from")


class ActionMaskObservation(gym.Wrapper):
    """The env with its observation flattened and its action mask appended (float32, one row).

    ``source`` is ``mask_source``'s answer. A mask at an episode's last step is not checked for
    an allowed action: nothing acts on it (a finished board game allows no move)."""

    def __init__(self, env: gym.Env, source: str, env_id: str) -> None:
        super().__init__(env)
        self.source, self.env_id = source, env_id
        action = env.action_space
        if isinstance(action, gym.spaces.Discrete):
            self.nvec: tuple[int, ...] = (int(action.n),)
        else:
            assert isinstance(action, gym.spaces.MultiDiscrete), "mask_width() rules out other action spaces"
            self.nvec = tuple(int(k) for k in action.nvec.reshape(-1))
        space = env.observation_space
        self._key: str | None = None  # the one other entry of a Dict observation, taken as it is
        if source == "observation":
            assert isinstance(space, gym.spaces.Dict)
            rest = {k: v for k, v in space.spaces.items() if k != MASK_KEY}
            # {"observation": planes, "action_mask": ...} (PettingZoo's layout): the planes themselves,
            # so that an image stays an image
            self._key = next(iter(rest)) if len(rest) == 1 else None
            space = rest[self._key] if self._key is not None else gym.spaces.Dict(rest)
        self.inner = space  # the observation without its mask
        # a Dict of images and vectors: flattened images first, for the CNNs (ascent.envs.multi_input)
        self.image_keys = image_keys(space)
        flat = (image_first_space(space, self.image_keys) if self.image_keys and isinstance(space, gym.spaces.Dict)
                else gym.spaces.flatten_space(space))
        if not isinstance(flat, gym.spaces.Box):
            raise AscentError(f"{env_id}'s observation space {space} does not flatten to a vector")
        width = sum(self.nvec)
        self.observation_space = gym.spaces.Box(
            np.concatenate([flat.low, np.zeros(width)]).astype(np.float32),
            np.concatenate([flat.high, np.ones(width)]).astype(np.float32), dtype=np.float32)
        self._steps = 0

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        obs, info = self.env.reset(**kwargs)
        self._steps = 0
        return self._with_mask(obs, info, False), info

    def step(self, action: Any) -> tuple[np.ndarray, Any, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        return self._with_mask(obs, info, bool(terminated or truncated)), reward, terminated, truncated, info

    def _with_mask(self, obs: Any, info: dict, ended: bool) -> np.ndarray:
        where = f"of env {self.env_id} at step {self._steps}" if self._steps else f"of env {self.env_id} at reset"
        if self.source == "observation":
            mask = obs[MASK_KEY]
            rest = obs[self._key] if self._key is not None else {k: obs[k] for k in self.inner.spaces}  # type: ignore[attr-defined]
        elif self.source == "method":
            mask, rest = _method(self.env)(), obs
        else:
            if MASK_KEY not in info:
                raise AscentError(f"env {self.env_id} gave no info['{MASK_KEY}'] at step {self._steps}, where its reset "
                                  "gave one; give the mask in every reset's and step's info")
            mask, rest = info[MASK_KEY], obs
        return np.concatenate([self.flatten(rest), check_mask(mask, self.nvec, where, terminal=ended)])

    def flatten(self, rest: Any) -> np.ndarray:
        """The observation without its mask as the row's first columns."""
        return flatten_row(self.inner, self.image_keys, rest)


def trained_source(env: gym.Env, env_id: str) -> str:
    """Where ``env`` gives the action mask a policy was trained with (``mask_source``'s answer);
    AscentError where it no longer gives one."""
    source = mask_source(env)
    if source is None:
        raise AscentError(f"{env_id} no longer gives the action mask this agent was trained with (info['{MASK_KEY}'], "
                          "an action_masks() method or a Dict observation's entry)")
    return source
