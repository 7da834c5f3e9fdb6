"""A vector env the user builds, trained as it is: ``ascent.train("ppo", env=make_vector_env)``
where ``make_vector_env()`` returns a ``gymnasium.vector.VectorEnv`` (its own batched simulator,
``gym.make_vec`` with wrappers of its own, an env library's vector API), as SB3 takes a VecEnv.

ascent steps it as it steps the vector envs it makes itself (``GymnasiumVecEnv``'s per-step
path): the env must autoreset in the same step (``AutoresetMode.SAME_STEP``), which gives the
final observation of an ending episode in ``info["final_obs"]`` so that truncation bootstraps
from it. Its observations may be of any space ascent takes: Box ones as they are, Dict, Tuple and
Discrete ones flattened row by row as ascent's own envs flatten them (a Dict's images first, for
the CNNs). Its state is its own, so a resume starts fresh episodes, and the number of envs is the
vector env's.
"""

from __future__ import annotations

from typing import Any, Callable

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode

from ascent.envs.gym_adapter import GymnasiumVecEnv, _Shard, action_spec, observation_layout
from ascent.envs.multi_input import flatten_row
from ascent.errors import AscentError

__all__ = ["VectorFactory", "UserVectorEnv", "probed_factory"]


class VectorFactory:
    """A user's function that makes a vector env, with the number of envs its probe had."""

    def __init__(self, make: Callable[[], Any], num_envs: int) -> None:
        self.make, self.num_envs = make, num_envs

    def __call__(self) -> Any:
        return self.make()


def probed_factory(make: Callable[[], Any]) -> tuple[Callable[[], Any], str | None]:
    """(``make`` as ascent calls it, the id of the spec what it makes has, if any), from one probe,
    closed again: a ``VectorFactory`` where it makes a vector env, else ``make`` itself."""
    probe = make()
    spec_id = getattr(getattr(probe, "spec", None), "id", None)
    factory = VectorFactory(make, probe.num_envs) if isinstance(probe, gym.vector.VectorEnv) else make
    if hasattr(probe, "close"):
        probe.close()
    return factory, spec_id


class UserVectorEnv(GymnasiumVecEnv):
    """``GymnasiumVecEnv`` over a vector env the user made (see the module's docstring)."""

    def __init__(self, vec: Any, env_id: str, device: torch.device | str = "cpu") -> None:  # noqa: D107
        try:
            self._check(vec, env_id)
        except BaseException:
            vec.close()
            raise
        self.vec = vec
        self.env_id, self.num_envs, self.device = env_id, int(vec.num_envs), torch.device(device)
        self.reports_games, self._games = False, []
        self.action = action_spec(vec.single_action_space)
        self.action_mask = None  # a user's vector env gives no mask ascent reads
        space = vec.single_observation_space
        self.obs_dim, self.image, flatten = observation_layout(space)
        self._keys = (self.image or {}).get("keys")  # a Dict's images, flattened first (flatten_row)
        spec = getattr(vec, "spec", None)
        self.reward_threshold = getattr(spec, "reward_threshold", None)
        self.max_episode_steps = getattr(spec, "max_episode_steps", None)
        self._workers, self._own_count = [], self.num_envs
        self._own = _Shard(vec, 0, env_id, False)
        self.vector_mode, self.env_workers, self.writes_arrays, self.flatten_obs = "user", 1, False, flatten
        self._obs_shape = (self.num_envs, self.obs_dim)
        if self.action.kind == "box":
            self._low = np.asarray(self.action.low, dtype=np.float32).reshape(self.action.shape)
            self._high = np.asarray(self.action.high, dtype=np.float32).reshape(self.action.shape)
        self._steps = 0

    @staticmethod
    def _check(vec: Any, env_id: str) -> None:
        mode = vec.metadata.get("autoreset_mode")
        if mode != AutoresetMode.SAME_STEP:
            raise AscentError(f"{env_id}'s vector env autoresets in {getattr(mode, 'name', mode)!s} mode; ascent needs the "
                              "final observation of an ending episode in the same step: make it with "
                              "autoreset_mode=gymnasium.vector.AutoresetMode.SAME_STEP (gym.make_vec(..., "
                              "vector_kwargs={'autoreset_mode': AutoresetMode.SAME_STEP}))")

    def reset(self, seed: int | list[int] | None = None) -> torch.Tensor:
        try:
            raw, _ = self.vec.reset(seed=seed)
        except AscentError:
            raise
        except Exception as e:  # noqa: BLE001 - the user's env: one line, not its traceback
            raise AscentError(f"env {self.env_id} failed at reset: {type(e).__name__}: "
                              f"{str(e).splitlines()[0] if str(e) else ''}") from None
        rows = self._rows(raw)
        self._check_finite(rows, None)
        return self._tensor(rows)

    def _rows(self, raw: Any) -> np.ndarray:
        if not self.flatten_obs:
            return super()._rows(raw)
        # the batch, env by env, as the single space's observations
        return np.stack([self._row(o) for o in gym.vector.utils.iterate(self.vec.observation_space, raw)])

    def _row(self, one: Any) -> np.ndarray:
        # one env's observation as its flat row, as ascent's own envs' wrappers give it
        return flatten_row(self.vec.single_observation_space, self._keys, one) if self.flatten_obs else super()._row(one)

    def get_state(self) -> dict[str, Any] | None:
        return None  # the user's simulator: ascent cannot know it has all of its state

    def set_state(self, state: dict[str, Any]) -> None:
        raise AscentError(f"{self.env_id}'s vector env state cannot be restored: a resume starts fresh episodes")
