"""Batched environments: the protocol the collector steps, and the factory that builds one.

Every batched env here autoresets in the *same* step: ``step`` returns the first observation of
the new episode in ``obs`` and the observation that truly followed the action in ``next_obs``
(the final observation where an episode ended). No dummy reset step ever reaches the collector.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Protocol

import torch

from ascent.distributions import ActionSpec

__all__ = ["BatchedEnv", "Step", "make_env"]


@dataclass
class Step:
    """One batched step; every field is ``[N, ...]``."""

    obs: torch.Tensor  # observation to act on next (already reset where the episode ended)
    next_obs: torch.Tensor  # observation that followed the action (final obs at an episode end)
    reward: torch.Tensor  # float32
    terminated: torch.Tensor  # bool
    truncated: torch.Tensor  # bool
    # (score, length) of each game that ended at this step, in env order, where the env reports
    # games apart from the learner's episodes (Atari in training: a lost life is terminal)
    games: list[tuple[float, int]] | None = None


class BatchedEnv(Protocol):
    """What the collector steps. An env may also set ``writes_arrays = True`` and offer
    ``step_into(actions, obs, next_obs, reward, terminated, truncated, check)`` and
    ``check_rows(next_obs, rewards)`` (as ``GymnasiumVecEnv`` does in sync mode): then fixed-length
    rollouts on the CPU are kept in NumPy buffers the env writes into (``Collector.collect``)."""

    num_envs: int
    obs_dim: int  # width of the flat float observation
    image: dict | None  # {"shape", "layout"} when that vector is an image's pixels
    flatten_obs: bool  # whether the env's own observations (Dict, Tuple, Discrete, ...) are flattened to it
    action: ActionSpec
    env_id: str
    reward_threshold: float | None

    def reset(self, seed: int | None = None) -> torch.Tensor: ...

    def step(self, actions: torch.Tensor) -> Step: ...

    def get_state(self) -> dict[str, Any] | None: ...

    def set_state(self, state: dict[str, Any]) -> None: ...

    def close(self) -> None: ...


def make_env(
    env_id: str,
    num_envs: int,
    *,
    backend: str = "gymnasium",
    vector_mode: str = "sync",
    device: torch.device | str = "cpu",
    render_mode: str | None = None,
    env_kwargs: dict[str, Any] | None = None,
    factory: Callable[[], Any] | None = None,
    training: bool = True,
    env_workers: int = 1,
    action_masks: bool = True,
    frame_stack: int = 0,
) -> BatchedEnv:
    """A batched env of ``num_envs`` copies of ``env_id`` (``gym.make(env_id, **env_kwargs)``), or of
    what ``factory()`` returns; raises AscentError for bad ids or spaces. ``training=False`` (for
    evaluation) leaves out what only training wants: an Atari game's life-loss terminal and reward
    clipping. ``env_workers`` > 1 steps a sync vector env's envs in that many processes, the
    trainer's among them. ``action_masks`` appends the env's action mask to each observation
    where it gives one (``ascent.envs.masks``; ``action.masked`` then says so). ``frame_stack`` > 1
    makes each observation the last that many, oldest first (images along their channels)."""
    if backend == "torch":
        from ascent.envs.native import make_native
        from ascent.errors import AscentError

        if env_kwargs or factory is not None:
            raise AscentError("env_backend='torch' runs ascent's own envs, which take no env_kwargs or factory; "
                              "use env_backend='gymnasium'")
        if env_workers > 1:
            raise AscentError(f"env_backend='torch' steps every env in one batch, in the trainer; env_workers="
                              f"{env_workers} needs env_backend='gymnasium'")
        if frame_stack:
            raise AscentError(f"frame_stack={frame_stack} stacks a Gymnasium env's observations; it needs "
                              "env_backend='gymnasium'")
        return make_native(env_id, num_envs, device=device)
    from ascent.envs.gym_adapter import GymnasiumVecEnv
    from ascent.envs.user_vector import UserVectorEnv, VectorFactory

    if isinstance(factory, VectorFactory):  # the user's own vector env
        from ascent.errors import AscentError

        apart = [f"{name}={value!r}" for name, value, default in (
            ("vector_mode", vector_mode, "sync"), ("env_workers", env_workers, 1), ("frame_stack", frame_stack, 0))
            if value != default]
        if apart:
            raise AscentError(f"{', '.join(apart)}: these shape the vector envs ascent makes; a vector env of your "
                              "own is stepped as it is: leave them at their defaults")
        return UserVectorEnv(factory(), env_id, device=device)
    return GymnasiumVecEnv(env_id, num_envs, vector_mode=vector_mode, device=device, render_mode=render_mode,
                           env_kwargs=env_kwargs, factory=factory, training=training, env_workers=env_workers,
                           action_masks=action_masks, frame_stack=frame_stack)
