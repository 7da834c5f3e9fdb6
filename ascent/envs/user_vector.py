"""A vector env the user builds, trained as it is: ``ascent.train("ppo", env=make_vector_env)``
where ``make_vector_env()`` returns a ``gymnasium.vector.VectorEnv`` (its own batched simulator,
``gym.make_vec`` with wrappers of its own, an env library's vector API), as SB3 takes a VecEnv.

ascent steps it as it steps the vector envs it makes itself (``GymnasiumVecEnv``'s per-step
path): the env must autoreset in the same step (``AutoresetMode.SAME_STEP``), which gives the
final observation of an ending episode in ``info["final_obs"]`` so that truncation bootstraps
from it, and its observations must be a Box (vectors or images). Its state is its own, so a
resume starts fresh episodes, and the number of envs is the vector env's.
"""

from __future__ import annotations

from typing import Any, Callable

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode

from ascent.envs.gym_adapter import GymnasiumVecEnv, _Shard, action_spec, observation_layout
from ascent.errors import AscentError

__all__ = ["VectorFactory", "UserVectorEnv"]


class VectorFactory:
    """A user's function that makes a vector env, with the number of envs its probe had."""

    def __init__(self, make: Callable[[], Any], num_envs: int) -> None:
        self.make, self.num_envs = make, num_envs

    def __call__(self) -> Any:
        return self.make()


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
        self.obs_dim, self.image, _ = observation_layout(vec.single_observation_space)
        spec = getattr(vec, "spec", None)
        self.reward_threshold = getattr(spec, "reward_threshold", None)
        self.max_episode_steps = getattr(spec, "max_episode_steps", None)
        self._workers, self._own_count = [], self.num_envs
        self._own = _Shard(vec, 0, env_id, False)
        self.vector_mode, self.env_workers, self.writes_arrays, self.flatten_obs = "user", 1, False, False
        self._obs_shape = (self.num_envs, *vec.single_observation_space.shape)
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
        space = vec.single_observation_space
        if not isinstance(space, gym.spaces.Box):
            raise AscentError(f"{env_id}'s vector env gives {type(space).__name__} observations; a vector env of your own "
                              "must give Box ones (vectors or images): flatten them in its sub-envs "
                              "(gymnasium.wrappers.FlattenObservation)")

    def get_state(self) -> dict[str, Any] | None:
        return None  # the user's simulator: ascent cannot know it has all of its state

    def set_state(self, state: dict[str, Any]) -> None:
        raise AscentError(f"{self.env_id}'s vector env state cannot be restored: a resume starts fresh episodes")
