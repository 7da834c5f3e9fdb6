"""Gymnasium vector envs behind the BatchedEnv protocol (same-step autoreset, final observations)."""

from __future__ import annotations

import base64
import collections
import dataclasses
import importlib
import importlib.util
import json
import multiprocessing
import os
import signal
import sys
import time
import types
from typing import Any, Callable

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import CloudpickleWrapper

from ascent.distributions import ActionSpec
from ascent.envs import Step, atari, masks
from ascent.envs.frames import stack_frames, stacked_image
from ascent.envs.multi_input import ImageFirst, image_keys, is_image
from ascent.errors import AscentError, suggest
from ascent.networks import image_layout

__all__ = ["GymnasiumVecEnv", "action_spec", "check_env_id", "observation_layout", "is_image"]


# Env namespaces whose ids register on importing a package: (the package, its registration, the extra)
_NAMESPACES = {
    "MinAtar/": ("minatar.gym", "register_envs", "minatar"),
    "ALE/": ("ale_py", None, "atari"),
    "NoFrameskip-v4": ("ale_py", None, "atari"),  # a suffix: the v4 Atari ids
}
# Gymnasium's env families whose simulator is an optional package: (its name, ascent's extra for it).
# Gymnasium's own hint for Box2D builds box2d-py from source (it needs swig and a compiler); the
# extra installs the prebuilt wheel.
_SIMULATORS = {"gymnasium.envs.box2d.": ("Box2D", "box2d"), "gymnasium.envs.mujoco.": ("MuJoCo", "mujoco")}
# Modules a namespace's package imports at its own import but uses only to draw: minatar imports
# seaborn (and with it scipy.stats) for the colour palette of its rgb_array frames, 2-3 s of every
# MinAtar run's start-up; they are bound lazily (loaded at first use, as --video does)
_DRAWING_ONLY = {"minatar.gym": ("seaborn",)}


class _LoadedOnFirstUse(types.ModuleType):
    """Stands in sys.modules for module ``name`` until an attribute is asked of it, then imports it.
    (importlib.util.LazyLoader does not serve here: an ``import`` statement reads the module's
    ``__spec__``, which loads it.)"""

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self._real: types.ModuleType | None = None

    def __getattr__(self, attr: str) -> Any:
        if self._real is None:
            if sys.modules.get(self.__name__) is self:
                del sys.modules[self.__name__]
            self._real = importlib.import_module(self.__name__)
        return getattr(self._real, attr)


def _lazy(name: str) -> None:
    """Bind ``name`` to a stand-in that imports it at first use; left alone if it is already
    imported or not installed (the importing package then handles its absence as it would)."""
    if name not in sys.modules and importlib.util.find_spec(name) is not None:
        sys.modules[name] = _LoadedOnFirstUse(name)


def _register_namespace(env_id: str) -> None:
    """Register the envs of ``env_id``'s namespace (MinAtar, ALE) from their package, once."""
    for prefix, (module, register, extra) in _NAMESPACES.items():
        if (env_id.startswith(prefix) or env_id.endswith(prefix)) and env_id not in gym.registry:
            for name in _DRAWING_ONLY.get(module, ()):
                _lazy(name)
            try:
                mod = importlib.import_module(module)
            except ImportError:
                raise AscentError(f"{env_id} needs the {module.split('.')[0]} package: "
                                  f"pip install 'ascent[{extra}]'") from None
            if register is not None:
                getattr(mod, register)()
            else:
                gym.register_envs(mod)


def check_env_id(env_id: str) -> gym.envs.registration.EnvSpec:
    """The registered spec, importing ``module:`` first; AscentError with suggestions otherwise."""
    name = env_id
    if env_id.startswith("factory:"):  # what train() records for a Python factory's unregistered env
        raise AscentError(f"{env_id} was made by a Python factory, which ascent cannot make again from its name: "
                          "evaluate it with ascent.evaluate(RUN, env=factory), or register the env "
                          "(gymnasium.register) and train by its id")
    try:
        if ":" in env_id:
            module, name = env_id.split(":", 1)
            _import_env_module(env_id, module)
        _register_namespace(name)
        return gym.spec(name)
    except ModuleNotFoundError as e:
        raise AscentError(f"cannot import the module of env {env_id!r}: {e}; check the 'module:Env-vN' form, "
                          "and run from the directory that holds the module (or put it on PYTHONPATH)") from None
    except gym.error.Error:
        raise AscentError(
            f"unknown env id {env_id!r}{suggest(name, gym.registry.keys())}; "
            "give a registered Gymnasium id or 'module:EnvName-vN'"
        ) from None


def _make(make_one: Callable[[], gym.Env], env_id: str) -> gym.Env:
    """One env from ``make_one``, whose failures (bad kwargs, a factory that is not one) are one line."""
    try:
        env = make_one()
    except AscentError:
        raise
    except gym.error.DependencyNotInstalled as e:
        raise AscentError(_missing_simulator(env_id, e)) from None
    except Exception as e:  # noqa: BLE001 - the user's env or kwargs: one line, not a traceback
        raise AscentError(f"making env {env_id} raised {type(e).__name__}: {e}") from None
    if not isinstance(env, gym.Env):
        raise AscentError(f"the env factory for {env_id} returned {type(env).__name__}, not a gymnasium.Env; "
                          "give env=lambda: gym.make(...)")
    return env


def _missing_simulator(env_id: str, error: Exception) -> str:
    spec = gym.registry.get(env_id.split(":", 1)[-1])
    entry = str(getattr(spec, "entry_point", ""))
    for prefix, (package, extra) in _SIMULATORS.items():
        if entry.startswith(prefix):
            return f"{env_id} needs {package}, which is not installed: pip install 'ascent[{extra}]'"
    return f"making env {env_id} needs a package that is not installed: {error}"


def _a(noun: str) -> str:
    return ("an " if noun[0] in "aeiou" else "a ") + noun


def _import_env_module(env_id: str, module: str) -> None:
    """Import the module that registers a ``module:Env-vN`` env; the current directory is
    searched too, as ``python -m`` would (the ``ascent`` script's own folder is on the path instead)."""
    cwd = os.getcwd()
    if cwd not in sys.path and "" not in sys.path:
        sys.path.append(cwd)
    try:
        importlib.import_module(module)
    except ModuleNotFoundError:
        raise
    except SystemExit as e:
        raise AscentError(f"the module of env {env_id!r} called sys.exit({e.code}) on import; fix {module}") from None
    except Exception as e:  # noqa: BLE001 - the user's module: one line naming it, not its traceback
        raise AscentError(f"importing the module of env {env_id!r} raised {type(e).__name__}: {e}") from None


def action_spec(space: gym.Space) -> ActionSpec:
    if isinstance(space, gym.spaces.Discrete):
        start = int(space.start)
        return ActionSpec("discrete", n=int(space.n), start=(start,) if start else ())
    if isinstance(space, gym.spaces.MultiDiscrete):
        if space.nvec.ndim != 1:
            raise AscentError(f"unsupported action space {space}; ascent supports a flat MultiDiscrete(nvec)")
        starts = tuple(int(k) for k in space.start)
        return ActionSpec("multi_discrete", nvec=tuple(int(k) for k in space.nvec), start=starts if any(starts) else ())
    if isinstance(space, gym.spaces.MultiBinary):
        if len(space.shape) != 1:
            raise AscentError(f"unsupported action space {space}; ascent supports a flat MultiBinary(n)")
        return ActionSpec("multi_binary", n=int(space.shape[0]))
    if isinstance(space, gym.spaces.Box) and np.issubdtype(space.dtype, np.floating):
        return ActionSpec(
            "box",
            shape=tuple(space.shape),
            low=[float(x) for x in space.low.reshape(-1)],
            high=[float(x) for x in space.high.reshape(-1)],
        )
    raise AscentError(
        f"unsupported action space {space}; ascent supports Discrete, MultiDiscrete, MultiBinary and float Box actions"
    )


_FLATTENABLE = (gym.spaces.Box, gym.spaces.Discrete, gym.spaces.MultiDiscrete, gym.spaces.MultiBinary,
                gym.spaces.Dict, gym.spaces.Tuple)


def _flattenable(space: gym.Space) -> bool:
    if isinstance(space, gym.spaces.Dict):
        return all(_flattenable(s) for s in space.spaces.values())
    if isinstance(space, gym.spaces.Tuple):
        return all(_flattenable(s) for s in space.spaces)
    return isinstance(space, _FLATTENABLE)


def observation_layout(space: gym.Space) -> tuple[int, dict | None, bool]:
    """(flat observation width, image description or None, whether each obs must be flattened).

    Box observations are used as they are (reshaped to a vector); Dict, Tuple, Discrete,
    MultiDiscrete and MultiBinary ones are flattened by Gymnasium's ``flatten`` (Discrete parts
    one-hot, Dict keys in sorted order); images (uint8, or bool planes) keep their shape for the CNN
    encoder. A Dict of images and vectors is flattened images first (``ascent.envs.multi_input``):
    its description is the first image's, with the image entries' ``keys``, the other images'
    descriptions (``more``) and the ``extra`` columns after the pixels.
    """
    if is_image(space):
        shape = tuple(space.shape or ())
        scale = 255.0 if space.dtype == np.uint8 else 1.0  # what the encoder divides by: pixels, or bits
        return int(np.prod(shape)), {"shape": list(shape), "layout": image_layout(shape), "scale": scale}, False
    keys = image_keys(space)
    if keys is not None and _flattenable(space):
        assert isinstance(space, gym.spaces.Dict)
        images = [observation_layout(space.spaces[k])[1] or {} for k in keys]
        pixels = sum(int(np.prod(space.spaces[k].shape or ())) for k in keys)
        extra = int(gym.spaces.flatdim(space)) - sum(int(gym.spaces.flatdim(space.spaces[k])) for k in keys)
        return pixels + extra, {**images[0], "keys": list(keys), "more": images[1:], "extra": extra}, True
    if isinstance(space, gym.spaces.Box):
        return int(np.prod(space.shape)), None, False
    if _flattenable(space):
        return int(gym.spaces.flatdim(space)), None, True
    raise AscentError(
        f"unsupported observation space {space}; ascent supports Box (vectors or uint8 images), Discrete, "
        "MultiDiscrete, MultiBinary, and Dict/Tuple of those"
    )


def policy_env(env: gym.Env, env_id: str, mask: str | None, flatten: bool, frame: dict[str, Any] | None,
               frame_stack: int) -> gym.Env:
    """One env with its observations as the policy reads them: the action mask appended where it
    gives one (``mask``, a ``masks.mask_source`` answer), Dict and Tuple observations flattened
    (images first, ``frame["keys"]``), and the last ``frame_stack`` observations stacked (an
    image's along its channels, ``frame`` being one frame's description; under the mask, so the
    newest mask alone follows the stacked pixels)."""
    if mask is not None and frame is not None and frame_stack > 1:
        return masks.ActionMaskObservation(stack_frames(env, frame_stack, frame), mask, env_id)
    if mask is not None:  # flattens the rest of the observation itself
        env = masks.ActionMaskObservation(env, mask, env_id)
    elif flatten and frame is not None and "keys" in frame:
        env = ImageFirst(env, frame["keys"])  # the pixels first, for the CNNs, then the vectors
    elif flatten:
        env = gym.wrappers.FlattenObservation(env)
    return stack_frames(env, frame_stack, frame)


# Attributes of an unwrapped classic-control env that, with its RNG, make up its whole state.
_STATE_TYPES = (np.ndarray, float, int, bool, np.floating, np.integer, type(None), tuple)


class GymnasiumVecEnv:
    """``gym.make_vec`` in SAME_STEP autoreset mode, with tensors in and out."""

    def __init__(
        self,
        env_id: str,
        num_envs: int,
        vector_mode: str = "sync",
        device: torch.device | str = "cpu",
        render_mode: str | None = None,
        env_kwargs: dict[str, Any] | None = None,
        factory: Callable[[], gym.Env] | None = None,
        training: bool = True,
        env_workers: int = 1,
        action_masks: bool = True,
        frame_stack: int = 0,
    ) -> None:
        kwargs: dict[str, Any] = {**(env_kwargs or {}), **({"render_mode": render_mode} if render_mode else {})}
        # an env wrapped in atari.GameScore (Atari in training): the learner's episodes are lives,
        # episodes.csv's are games
        self.reports_games = False
        self._games: list[tuple[float, int]] = []
        if factory is None:
            spec = check_env_id(env_id)
            name = env_id.split(":", 1)[1] if ":" in env_id else env_id

            def make_one() -> gym.Env:
                return gym.make(name, **kwargs)

            if atari.is_atari(name):

                def make_one() -> gym.Env:
                    return atari.make(name, training, **kwargs)
        else:
            spec = None
            make_one = factory
        self.env_id = env_id
        self.num_envs = num_envs
        self.device = torch.device(device)
        # Check spaces on one env first, so a bad space fails before any subprocess starts.
        probe = _make(make_one, env_id)
        try:
            spec = spec or probe.spec
            self.action = action_spec(probe.action_space)
            mask = None  # where the env gives its action mask (ascent.envs.masks), if it does and masks are on
            if action_masks and masks.mask_width(probe.action_space):
                mask = masks.mask_source(probe, may_reset=factory is not None or not atari.is_atari(name))
            self.obs_dim, self.image, flatten = observation_layout(probe.observation_space)
            if mask is not None:
                inner = masks.ActionMaskObservation(probe, mask, env_id)
                # the pixels as the CNN reads them, then the mask; or one flat vector ending in it
                self.obs_dim, self.image, flatten = observation_layout(
                    inner.inner if is_image(inner.inner) or inner.image_keys else inner.observation_space)
                self.obs_dim, flatten = self.obs_dim + (self.action.param_dim if self.image else 0), False
                self.action = dataclasses.replace(self.action, masked=True)
            self.reports_games = atari.reports_games(probe)
            frame = self.image  # one frame, as stacking reads it
            if frame_stack and frame is not None and "keys" in frame:
                raise AscentError(f"frame_stack={frame_stack} stacks images or vectors, and {env_id}'s observations are "
                                  f"a Dict of both; set frame_stack=0 (or stack the frames in the env)")
            if frame_stack and frame is not None:
                if factory is None and atari.is_atari(name):
                    raise AscentError(f"frame_stack={frame_stack}: {env_id}'s Atari preprocessing stacks "
                                      f"{atari.FRAME_STACK} frames already; set frame_stack=0")
                if mask == "observation":
                    raise AscentError(f"frame_stack={frame_stack} stacks an image's channels, and {env_id}'s image "
                                      "comes in a Dict beside its action mask, which ascent does not stack; set "
                                      "frame_stack=0, or give the mask in info['action_mask']")
                if frame_stack > 1:
                    self.image = stacked_image(frame, frame_stack)
            if mask is not None and frame is not None:  # the stacked pixels, then the newest mask
                self.obs_dim += (max(frame_stack, 1) - 1) * (self.obs_dim - self.action.param_dim)
            else:
                self.obs_dim *= max(frame_stack, 1)  # the frames oldest first, so an action mask stays last
        finally:
            probe.close()
        self.action_mask = mask  # where the env gives its action mask (a key of masks.SOURCES), or None
        self.reward_threshold = None if spec is None else spec.reward_threshold
        self.max_episode_steps = None if spec is None else spec.max_episode_steps

        def make_flat() -> gym.Env:
            return policy_env(make_one(), env_id, mask, flatten, frame, frame_stack)

        trainer = os.getpid()

        def make_in_worker() -> gym.Env:
            # A SIGTERM to the whole process group (kill -- -PGID, a scheduler's stop) must reach
            # the trainer only: it checkpoints, then closes the workers. A worker killed by it
            # first would break the env's pipe mid-step and lose everything since the last
            # checkpoint. A worker still ends when the trainer dies: its pipe closes. Gymnasium
            # also calls this once in the trainer itself (a probe of the spaces): not there.
            if os.getpid() != trainer:
                signal.signal(signal.SIGTERM, signal.SIG_IGN)
            return _StateAccess(make_flat())

        if env_workers > 1 and vector_mode != "sync":
            raise AscentError(f"env_workers={env_workers} splits a sync vector env; with vector_mode={vector_mode!r} "
                              "every env already has its own process: set env_workers=1")
        if not 0 <= env_workers <= num_envs:
            raise AscentError(f"env_workers={env_workers} must be between 0 (one per core) and num_envs={num_envs}")
        cores = cpu_cores()
        # a daemonic process (a pool's worker, as seeds=K trains in) may not start processes, and
        # its sibling workers already fill the cores: there one per core is this one
        daemonic = multiprocessing.current_process().daemon
        if daemonic and (asked := env_processes_asked(env_workers, vector_mode)):
            raise AscentError(f"{asked}: this process is a pool's daemonic worker, which may not start env "
                              "processes; set env_workers=1 and vector_mode='sync' (or train outside the pool)")
        if env_workers == 0:
            # an async vector env already gives every env its own process
            env_workers = min(num_envs, cores) if vector_mode == "sync" and not daemonic else 1
        # shard k holds envs bounds[k] to bounds[k + 1] - 1; shard 0 steps here, the others in workers
        bounds = [num_envs * k // env_workers for k in range(env_workers + 1)]
        self._own_count = bounds[1]  # envs 0 to _own_count - 1 step in this process
        self._workers: list[_ShardWorker] = []
        if vector_mode == "sync":
            self.vec: Any = gym.vector.SyncVectorEnv([make_flat] * self._own_count,
                                                     autoreset_mode=AutoresetMode.SAME_STEP)
        else:
            self.vec = gym.vector.AsyncVectorEnv([make_in_worker] * num_envs, autoreset_mode=AutoresetMode.SAME_STEP)
        try:
            for start, stop in zip(bounds[1:-1], bounds[2:]):
                self._workers.append(_ShardWorker(make_flat, start, stop, env_id, self.reports_games, self.obs_dim,
                                                  self.action, spin=0.01 if env_workers <= cores else 0.0))
        except BaseException:
            self.close()
            raise
        self._own = _Shard(self.vec, 0, env_id, self.reports_games)
        self.vector_mode = vector_mode
        self.env_workers = env_workers
        self.writes_arrays = vector_mode == "sync"  # offers step_into
        # one observation's shape as the sub-envs return it (flattened where they flatten)
        self._obs_shape = (num_envs, *self.vec.single_observation_space.shape)  # type: ignore[union-attr, misc]
        self.flatten_obs = flatten
        if self.action.kind == "box":
            self._low = np.asarray(self.action.low, dtype=np.float32).reshape(self.action.shape)
            self._high = np.asarray(self.action.high, dtype=np.float32).reshape(self.action.shape)
        self._steps = 0

    def _obs(self, obs: np.ndarray) -> torch.Tensor:
        return self._tensor(np.asarray(obs, dtype=np.float32).reshape(self.num_envs, -1))

    def reset(self, seed: int | list[int] | None = None) -> torch.Tensor:
        if self._workers:
            # as the one vector env seeds them: env i with seed + i (or seed[i])
            seeds: list[int | None] = [None] * self.num_envs if seed is None else (
                list(seed) if isinstance(seed, list) else [seed + i for i in range(self.num_envs)])
            for w in self._workers:
                w.send(("reset", seeds[w.start:w.stop]))
            parts = [self._own.reset(seeds[:self._own_count])] + [w.receive() for w in self._workers]
            obs = np.concatenate([np.asarray(p, dtype=np.float32).reshape(len(p), -1) for p in parts])
        else:
            obs = self._own.reset(seed)
        self._check_finite(obs, None)
        return self._obs(obs)

    def step(self, actions: torch.Tensor) -> Step:
        # the sampler's actions are CPU tensors outside autograd: their NumPy view, without a copy
        a = actions.numpy() if actions.is_cpu and not actions.requires_grad else actions.detach().cpu().numpy()
        n = self.num_envs
        if self.writes_arrays:
            obs = np.empty((n, self.obs_dim), dtype=np.float32)
            next_obs = np.empty_like(obs)
            reward = np.empty(n, dtype=np.float32)
            terminated = np.empty(n, dtype=bool)
            truncated = np.empty(n, dtype=bool)
            self.step_into(a, obs, next_obs, reward, terminated, truncated)
        else:
            try:
                raw, reward, terminated, truncated, info = self.vec.step(self._env_actions(a))
            except AscentError:
                raise
            except Exception as e:  # noqa: BLE001 - the user's env: one line, not its traceback
                raise AscentError(f"env {self.env_id} failed at step {self._steps + 1}: {type(e).__name__}: "
                                  f"{str(e).splitlines()[0] if str(e) else ''}") from None
            if self.reports_games:
                # a game ends on a step that also ends the learner's episode: in SAME_STEP mode that
                # step's own info is the vector env's final_info (its info is the reset's)
                final = info.get("final_info", {})
                if "_game_score" in final:
                    self._games += [(float(final["game_score"][i]), int(final["game_length"][i]))
                                    for i in np.flatnonzero(final["_game_score"])]
            obs = self._rows(raw)
            next_obs = obs
            if "_final_obs" in info and info["_final_obs"].any():
                next_obs = obs.copy()
                for i in np.flatnonzero(info["_final_obs"]):
                    next_obs[i] = self._row(info["final_obs"][i])
            self._steps += 1
            reward = np.asarray(reward, dtype=np.float32)
            self._check_finite(next_obs, reward)
        return Step(
            obs=self._tensor(obs),
            next_obs=self._tensor(next_obs),
            reward=self._tensor(reward),
            terminated=self._tensor(np.asarray(terminated, dtype=bool)),
            truncated=self._tensor(np.asarray(truncated, dtype=bool)),
            games=self.pop_games() if self.reports_games else None,
        )

    def _rows(self, raw: Any) -> np.ndarray:
        """The vector env's batch of observations as float32 rows [N, obs_dim]."""
        return np.asarray(raw, dtype=np.float32).reshape(self.num_envs, -1)

    def _row(self, one: Any) -> np.ndarray:
        """One env's observation (an ending episode's final one) as its float32 row."""
        return np.asarray(one, dtype=np.float32).reshape(-1)

    def pop_games(self) -> list[tuple[float, int]]:
        """(score, length) of the games that ended since the last call, in order (``reports_games``)."""
        games, self._games = self._games, []
        return games

    def _env_actions(self, a: np.ndarray) -> np.ndarray:
        if self.action.kind == "multi_binary":
            return a.astype(np.int8)
        if self.action.kind == "box":
            # The sampled action keeps its log-prob; only what the env receives is clipped.
            return np.clip(a.reshape(self.num_envs, *self.action.shape), self._low, self._high)
        return self.action.to_env(a)

    def step_into(self, actions: np.ndarray, obs: np.ndarray, next_obs: np.ndarray, reward: np.ndarray,
                  terminated: np.ndarray, truncated: np.ndarray, check: bool = True) -> None:
        """``step`` written into NumPy rows (``obs``/``next_obs`` [N, obs_dim] float32, the rest
        [N]), for a collector that keeps its rollout in preallocated buffers; sync mode only
        (``writes_arrays``). ``check=False`` leaves the finiteness check to one ``check_rows``
        call over the whole rollout.

        ``SyncVectorEnv.step`` in SAME_STEP mode, value for value: each sub-env stepped with its
        action, reset without a seed when it ends, the ending observation kept in ``next_obs``.
        The vector env's info merging and batch copies cost about half as much again as stepping
        eight CartPoles, so the sub-envs are stepped here."""
        if not self.writes_arrays:
            raise RuntimeError(f"step_into needs vector_mode='sync', not {self.vector_mode!r}")
        if not (obs.flags.c_contiguous and next_obs.flags.c_contiguous):
            raise ValueError("step_into writes obs and next_obs through reshaped views: pass C-contiguous rows")
        step = self._steps + 1
        env_actions = self._env_actions(actions)
        for w in self._workers:  # they step their shards while this process steps its own
            w.start_step(env_actions[w.start:w.stop], step)
        own = self._own_count
        waiting = list(self._workers)
        try:
            rewards, ends, limits, final, games = self._own.step(env_actions[:own], step, obs[:own])
            next_obs[:own] = obs[:own]
            for i, o in final:
                next_obs[i] = o
            reward[:own] = rewards  # each float rounds to float32 as the float64 array's cast would
            terminated[:own] = ends
            truncated[:own] = limits
            self._games += [(score, length) for _, score, length in games]
            while waiting:
                w = waiting.pop(0)
                rows = slice(w.start, w.stop)
                self._games += w.finish_step(obs[rows], next_obs[rows], reward[rows], terminated[rows],
                                             truncated[rows])
        finally:
            for w in waiting:  # a step failed: the other workers' replies are read, so none is left over
                w.drain()
        self._steps += 1
        if check:
            self._check_finite(next_obs, reward)

    def check_rows(self, next_obs: np.ndarray, rewards: np.ndarray) -> None:
        """The finiteness check of the last T steps (``next_obs`` [T, N, obs_dim], ``rewards``
        [T, N]) at once, naming the first step and env that failed as the per-step check would."""
        if np.isfinite(next_obs).all() and np.isfinite(rewards).all():
            return
        steps = len(rewards)
        for t in range(steps):
            self._check_finite(next_obs[t], rewards[t], step=self._steps - steps + t + 1)

    def _tensor(self, x: np.ndarray) -> torch.Tensor:
        t = torch.from_numpy(x)
        return t if self.device.type == "cpu" else t.to(self.device)

    def _check_finite(self, obs: np.ndarray, reward: np.ndarray | None, step: int | None = None) -> None:
        step = self._steps if step is None else step
        if not np.isfinite(obs).all():
            env = int(np.flatnonzero(~np.isfinite(np.asarray(obs).reshape(self.num_envs, -1)).all(1))[0])
            raise AscentError(f"env {self.env_id} returned a non-finite observation at step {step}, env index {env}")
        if reward is not None and not np.isfinite(reward).all():
            env = int(np.flatnonzero(~np.isfinite(reward))[0])
            raise AscentError(f"env {self.env_id} returned a non-finite reward at step {step}, env index {env}")

    # --- exact state, for resume -------------------------------------------------------------
    def get_state(self) -> dict[str, Any] | None:
        """JSON-able state of every sub-env, or None when it cannot be copied exactly."""
        if self.vector_mode != "sync":  # each env in its own process: asked through its _StateAccess
            states = list(self.vec.call("ascent_state"))
        else:
            for w in self._workers:
                w.send(("get_state",))
            states = [_env_state(env) for env in self.vec.envs]  # type: ignore[attr-defined]  # a SyncVectorEnv
            for w in self._workers:
                states += w.receive()
        if any(s is None for s in states):
            return None
        return {"envs": states, "steps": self._steps}

    def set_state(self, state: dict[str, Any]) -> None:
        if self.vector_mode != "sync":
            self.vec.set_attr("ascent_state", state["envs"])  # one state to each env's process
        else:
            for w in self._workers:
                w.send(("set_state", state["envs"][w.start:w.stop]))
            for env, s in zip(self.vec.envs, state["envs"][:self._own_count]):  # type: ignore[attr-defined]
                _set_env_state(env, s)
            for w in self._workers:
                w.receive()
        self._steps = state["steps"]

    def close(self) -> None:
        for w in self._workers:
            w.close()
        self._workers = []
        if hasattr(self, "vec"):
            self.vec.close()



class _Shard:
    """Sub-envs ``start``, ``start + 1``, ... of a vector env, stepped in this process: by the
    trainer for its own shard, by a ``_ShardWorker`` process for the others. Error messages name the
    env's index in the whole vector env."""

    def __init__(self, vec: Any, start: int, env_id: str, reports_games: bool) -> None:
        self.vec, self.start, self.env_id, self.reports_games = vec, start, env_id, reports_games
        self.space = vec.single_observation_space
        self.per_env = isinstance(vec, gym.vector.SyncVectorEnv)  # its sub-envs are here, to be checked one by one

    def reset(self, seed: int | list[int] | list[int | None] | None) -> np.ndarray:
        try:
            obs, _ = self.vec.reset(seed=seed)  # a list seeds env i with seed[i]
        except AscentError:
            raise
        except Exception as e:  # noqa: BLE001 - the user's env: one line, not its traceback
            if self.per_env:  # find the sub-env whose reset does not fit its space
                for i, env in enumerate(self.vec.envs):
                    self._check_observation(self._reset_one(env, i), 0, i, "reset observation")
            raise AscentError(f"env {self.env_id} raised {type(e).__name__} in reset(): {e}") from None
        return obs

    def step(self, actions: np.ndarray, step: int, rows: np.ndarray
             ) -> tuple[list, list, list, list[tuple[int, np.ndarray]], list[tuple[int, float, int]]]:
        """Each sub-env stepped with its action and reset without a seed when it ends; the
        observations after it written into ``rows`` (float32, one per env). Returns the rewards,
        the terminated and truncated flags, the (index, ending observation) of the envs that ended,
        and the (index, score, length) of the games that ended."""
        observations, rewards, ends, limits = [], [], [], []
        final, games = [], []
        i, what = 0, "step"
        try:  # one handler around the loop: the user's env raising becomes one line naming it
            for i, (env, action) in enumerate(zip(self.vec.envs, actions)):
                what = "step"
                o, r, te, tr, info = env.step(action)
                if step == 1:
                    self._check_step(o, r, te, tr, step, i)
                if "game_score" in info and self.reports_games:
                    games.append((i, float(info["game_score"]), int(info["game_length"])))
                rewards.append(r)
                ends.append(te)
                limits.append(tr)
                if te or tr:
                    final.append((i, np.asarray(o, dtype=np.float32).reshape(-1)))
                    what = "reset"
                    o, _ = env.reset()
                observations.append(o)
        except AscentError:
            raise
        except Exception as e:  # noqa: BLE001 - the user's env: one line, not its traceback
            raise AscentError(f"env {self.env_id} raised {type(e).__name__} in {what}() at step {step} "
                              f"(env index {self.start + i}): {e}") from None
        # through the sub-envs' own shape, cast to float32 as ``np.asarray(obs, np.float32)`` would
        try:
            rows.reshape(len(observations), *self.space.shape)[:] = observations
        except (ValueError, TypeError):
            for i, o in enumerate(observations):
                self._check_observation(o, step, i)
            raise
        return rewards, ends, limits, final, games

    def _reset_one(self, env: gym.Env, i: int) -> Any:
        try:
            return env.reset()[0]
        except AscentError:
            raise
        except Exception as e:  # noqa: BLE001 - the user's env: one line, not its traceback
            raise AscentError(f"env {self.env_id} raised {type(e).__name__} in reset() at step 0 "
                              f"(env index {self.start + i}): {e}") from None

    def _check_observation(self, o: Any, step: int, i: int, field: str = "observation") -> None:
        arr = np.asarray(o)
        if arr.dtype.kind not in "biuf":
            raise AscentError(f"env {self.env_id} returned {_a(field)} of dtype {arr.dtype} at step {step} "
                              f"(env index {self.start + i}); its observation_space declares {self.space}")
        if arr.shape != self.space.shape:
            raise AscentError(f"env {self.env_id} returned {_a(field)} of shape {arr.shape} at step {step} "
                              f"(env index {self.start + i}); its observation_space declares shape "
                              f"{self.space.shape}")

    def _check_step(self, o: Any, r: Any, te: Any, tr: Any, step: int, i: int) -> None:
        """The first step's outputs against the declared spaces and types (once: it costs a few µs)."""
        self._check_observation(o, step, i)
        if isinstance(r, (bool, np.bool_)) or not isinstance(r, (int, float, np.integer, np.floating)):
            raise AscentError(f"env {self.env_id} returned a reward of type {type(r).__name__} ({r!r}) at step "
                              f"{step} (env index {self.start + i}); a reward is a number")
        for name, flag in (("terminated", te), ("truncated", tr)):
            if not isinstance(flag, (bool, np.bool_)):
                raise AscentError(f"env {self.env_id} returned {name}={flag!r} ({type(flag).__name__}) at step "
                                  f"{step} (env index {self.start + i}); it must be a bool")


def env_processes_asked(env_workers: int, vector_mode: str) -> str | None:
    """The setting that asks for env processes beside this one (``env_workers=2``,
    ``vector_mode='async'``), as its error names it, or None where every env steps here."""
    if env_workers > 1:
        return f"env_workers={env_workers}"
    return None if vector_mode == "sync" else f"vector_mode={vector_mode!r}"


def cpu_cores() -> int:
    """The CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _acquire(sem: Any, spin: float, alive: Callable[[], bool]) -> bool:
    """Take ``sem``, trying without sleeping for the first ``spin`` seconds: a rollout's steps come a
    millisecond or so apart, and waking a sleeping process (on a virtual CPU above all) can take a
    good part of that. Then sleep on it, checking ``alive()`` every 50 ms; False once it is not.
    Trying pays only where each process has a core of its own (``spin`` 0 otherwise)."""
    end = time.perf_counter() + spin
    while time.perf_counter() < end:
        if sem.acquire(False):
            return True
    while not sem.acquire(timeout=0.05):
        if not alive():
            return False
    return True


def _step_layout(k: int, obs_dim: int, action_shape: tuple[int, ...]
                 ) -> tuple[list[tuple[str, Any, tuple[int, ...], int]], int]:
    """The fields of one worker's shared block, for ``k`` envs, as (name, dtype, shape, byte
    offset), and the block's size: the actions in, the step's outputs out, so that a step passes
    through memory, not a pipe. ``ctrl``: what the trainer asks (0 a step, 1 a message on the
    pipe), the step's number, the actions' dtype, the worker's status (0 ok, 1 an error on the
    pipe)."""
    width = int(np.prod(action_shape))
    fields = [  # the 8-byte fields first, so every view is aligned
        ("ctrl", np.int64, (4,)), ("reward", np.float64, (k,)), ("score", np.float64, (k,)),
        ("length", np.int64, (k,)), ("actions", np.uint8, (k * width * 8,)),
        ("rows", np.float32, (k, obs_dim)), ("final", np.float32, (k, obs_dim)),
        ("terminated", np.bool_, (k,)), ("truncated", np.bool_, (k,)), ("ended", np.bool_, (k,)),
        ("game", np.bool_, (k,)),
    ]
    layout, offset = [], 0
    for name, dtype, shape in fields:
        layout.append((name, dtype, shape, offset))
        offset += -(-int(np.prod(shape)) * np.dtype(dtype).itemsize // 8) * 8
    return layout, offset


def _step_buffers(buf: Any, layout: list[tuple[str, Any, tuple[int, ...], int]]) -> dict[str, np.ndarray]:
    """NumPy views of the shared block ``buf``, one per field of ``_step_layout``."""
    return {name: np.frombuffer(buf, dtype=dtype, count=int(np.prod(shape)), offset=offset).reshape(shape)
            for name, dtype, shape, offset in layout}


def _shard_main(conn: Any, request: Any, reply: Any, buf: Any, make: Any, start: int, stop: int, env_id: str,
                reports_games: bool, obs_dim: int, action_shape: tuple[int, ...], spin: float, trainer: int) -> None:
    """A worker process: makes envs ``start`` to ``stop - 1`` and steps them on the trainer's word:
    a step through the shared block (``_step_buffers``), anything else as a message on the pipe,
    answered ("ok", result) or ("error", the one-line message). Ends on the message None, or when
    the trainer has died."""
    # A SIGTERM or Ctrl-C to the whole process group must reach the trainer only: it checkpoints,
    # then closes its workers (as the async vector env's workers do).
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    k = stop - start
    b = _step_buffers(buf, _step_layout(k, obs_dim, action_shape)[0])
    ctrl = b["ctrl"]
    count = k * int(np.prod(action_shape))  # action values in the block
    shard: _Shard | None = None

    def make_shard() -> _Shard:
        vec = gym.vector.SyncVectorEnv([make.fn] * k, autoreset_mode=AutoresetMode.SAME_STEP)
        return _Shard(vec, start, env_id, reports_games)

    def error(e: Exception) -> str:
        if isinstance(e, AscentError):
            return str(e)
        return f"env {env_id} (envs {start}-{stop - 1}, in a worker process) raised {type(e).__name__}: {e}"

    try:
        while _acquire(request, spin, lambda: os.getppid() == trainer):
            if ctrl[0] == 0:  # a step
                try:
                    shard = shard or make_shard()
                    actions = np.frombuffer(b["actions"], dtype=np.dtype(chr(ctrl[2])), count=count)
                    rewards, ends, limits, final, games = shard.step(
                        actions.reshape(k, *action_shape).copy(), int(ctrl[1]), b["rows"])
                    b["reward"][:], b["terminated"][:], b["truncated"][:] = rewards, ends, limits
                    b["ended"][:] = False
                    for i, o in final:
                        b["ended"][i], b["final"][i] = True, o
                    b["game"][:] = False
                    for i, score, length in games:
                        b["game"][i], b["score"][i], b["length"][i] = True, score, length
                    ctrl[3] = 0
                except Exception as e:  # noqa: BLE001 - the user's env: one line, not its traceback
                    conn.send(("error", error(e)))
                    ctrl[3] = 1
                reply.release()
                continue
            message = conn.recv()
            if message is None:
                return
            try:
                shard = shard or make_shard()
                if message[0] == "reset":
                    result: Any = shard.reset(message[1])
                elif message[0] == "get_state":
                    result = [_env_state(env) for env in shard.vec.envs]
                else:  # "set_state"
                    for env, state in zip(shard.vec.envs, message[1]):
                        _set_env_state(env, state)
                    result = None
                conn.send(("ok", result))
            except Exception as e:  # noqa: BLE001 - the user's env: one line, not its traceback
                conn.send(("error", error(e)))
    except (EOFError, OSError):  # the trainer has gone
        return
    finally:
        if shard is not None:
            shard.vec.close()


def _action_shape(spec: ActionSpec) -> tuple[int, ...]:
    """One env's action, as the vector env's step hands it on."""
    if spec.kind == "box":
        return tuple(spec.shape)
    if spec.kind == "multi_discrete":
        return (len(spec.nvec),)
    if spec.kind == "multi_binary":
        return (int(spec.n),)
    return ()


class _ShardWorker:
    """The trainer's end of a ``_shard_main`` process, which steps envs ``start`` to ``stop - 1``."""

    def __init__(self, make: Callable[[], gym.Env], start: int, stop: int, env_id: str, reports_games: bool,
                 obs_dim: int, action: ActionSpec, spin: float) -> None:
        import multiprocessing

        self.start, self.stop, self.env_id, self.spin = start, stop, env_id, spin
        self.action_shape = _action_shape(action)
        layout, size = _step_layout(stop - start, obs_dim, self.action_shape)
        buf = multiprocessing.RawArray("b", size)
        self.buffers = _step_buffers(buf, layout)
        self.ctrl = self.buffers["ctrl"]
        self.request, self.reply = multiprocessing.Semaphore(0), multiprocessing.Semaphore(0)
        self.conn, child = multiprocessing.Pipe()
        self.process = multiprocessing.Process(
            target=_shard_main,
            args=(child, self.request, self.reply, buf, CloudpickleWrapper(make), start, stop, env_id, reports_games,
                  obs_dim, self.action_shape, spin, os.getpid()),
            daemon=True, name=f"ascent-envs-{start}-{stop - 1}")
        self.process.start()
        child.close()

    def start_step(self, actions: np.ndarray, step: int) -> None:
        """Hand the worker its envs' actions; it steps them while the trainer steps its own."""
        actions = np.ascontiguousarray(actions)
        if actions.shape != (self.stop - self.start, *self.action_shape) or actions.dtype.itemsize > 8:
            raise RuntimeError(f"actions of shape {actions.shape} and dtype {actions.dtype} for envs "
                               f"{self.start}-{self.stop - 1}, whose actions are {self.action_shape}")
        self.buffers["actions"][:actions.nbytes] = actions.reshape(-1).view(np.uint8)
        self.ctrl[0], self.ctrl[1], self.ctrl[2] = 0, step, ord(actions.dtype.char)
        self.request.release()

    def finish_step(self, obs: np.ndarray, next_obs: np.ndarray, reward: np.ndarray, terminated: np.ndarray,
                    truncated: np.ndarray) -> list[tuple[float, int]]:
        """Wait for the step handed over, write its outputs into the trainer's rows of the whole
        vector env (``obs`` etc. are those rows); returns the games that ended, in env order."""
        if not _acquire(self.reply, self.spin, self.process.is_alive):
            raise AscentError(self._gone())
        if self.ctrl[3]:
            self.receive()  # raises the worker's error
        b = self.buffers
        obs[:] = b["rows"]
        next_obs[:] = b["rows"]
        for i in np.flatnonzero(b["ended"]):
            next_obs[i] = b["final"][i]
        reward[:], terminated[:], truncated[:] = b["reward"], b["terminated"], b["truncated"]
        return [(float(b["score"][i]), int(b["length"][i])) for i in np.flatnonzero(b["game"])]

    def drain(self) -> None:
        """Wait for the step handed over and drop it (another shard's step failed)."""
        k = self.stop - self.start
        rows = np.empty((k, self.buffers["rows"].shape[1]), dtype=np.float32)
        try:
            self.finish_step(rows, rows.copy(), np.empty(k, np.float32), np.empty(k, bool), np.empty(k, bool))
        except AscentError:
            pass

    def send(self, message: Any) -> None:
        try:
            self.conn.send(message)
        except OSError:  # a broken pipe: the worker has gone
            raise AscentError(self._gone()) from None
        self.ctrl[0] = 1
        self.request.release()

    def receive(self) -> Any:
        try:
            status, result = self.conn.recv()
        except (EOFError, OSError):
            raise AscentError(self._gone()) from None
        if status == "error":
            raise AscentError(result)
        return result

    def _gone(self) -> str:
        self.process.join(timeout=1)
        return (f"the worker process of env {self.env_id} (envs {self.start}-{self.stop - 1}) ended "
                f"(exit code {self.process.exitcode}); with env_workers=1 every env steps in the trainer")

    def close(self) -> None:
        try:
            self.send(None)
        except AscentError:
            pass
        self.process.join(timeout=5)
        if self.process.is_alive():
            self.process.kill()
            self.process.join()
        self.conn.close()


def _encode(v: Any) -> Any:
    if isinstance(v, np.ndarray):  # its bytes: exact, and a frame stack's are a sixth of its digits
        a = np.ascontiguousarray(v)
        return {"bytes": base64.b64encode(a.tobytes()).decode(), "dtype": a.dtype.str, "shape": list(a.shape)}
    if isinstance(v, tuple):
        return {"tuple": [_encode(x) for x in v]}
    if isinstance(v, collections.deque):
        return {"deque": [_encode(x) for x in v], "maxlen": v.maxlen}
    if isinstance(v, list):
        return {"list": [_encode(x) for x in v]}
    if isinstance(v, dict):
        return {"dict": [[_encode(k), _encode(x)] for k, x in v.items()]}
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def _decode(v: Any) -> Any:
    if isinstance(v, dict) and "bytes" in v:
        return np.frombuffer(base64.b64decode(v["bytes"]), dtype=v["dtype"]).reshape(v["shape"]).copy()
    if isinstance(v, dict) and "ndarray" in v:  # as checkpoints before 2026-12-22 wrote arrays
        return np.asarray(v["ndarray"], dtype=v["dtype"])
    if isinstance(v, dict) and "tuple" in v:
        return tuple(_decode(x) for x in v["tuple"])
    if isinstance(v, dict) and "deque" in v:
        return collections.deque((_decode(x) for x in v["deque"]), maxlen=v["maxlen"])
    if isinstance(v, dict) and "list" in v:
        return [_decode(x) for x in v["list"]]
    if isinstance(v, dict) and "dict" in v:
        return {_decode(k): _decode(x) for k, x in v["dict"]}
    return v


class _StateAccess(gym.Wrapper):
    """The outermost wrapper of an async vector env's envs: ``call("ascent_state")`` reads each
    env's exact state in its process, ``set_attr("ascent_state", states)`` writes one into each."""

    @property
    def ascent_state(self) -> dict[str, Any] | None:
        return _env_state(self.env)

    @ascent_state.setter
    def ascent_state(self, state: dict[str, Any]) -> None:
        _set_env_state(self.env, state)


def _env_state(env: gym.Env) -> dict[str, Any] | None:
    """The exact state of one of Gymnasium's classic-control, MuJoCo or toy-text envs (Taxi,
    FrozenLake, CliffWalking, Blackjack) or an Atari or MinAtar game, with its wrappers' counters and frames,
    as JSON; None for any other env, whose state ascent cannot know it has all of."""
    base: Any = env.unwrapped
    module = base.__class__.__module__
    mujoco, ale = module.startswith("gymnasium.envs.mujoco"), module.startswith("ale_py")
    minatar = module.startswith("minatar")
    # the toy-text envs whose whole state is their fields: the grids', and Blackjack's (its hands are
    # lists of card values, the dealer's shown card's suit and face strings for its picture)
    grid = module in ("gymnasium.envs.toy_text.taxi", "gymnasium.envs.toy_text.frozen_lake",
                      "gymnasium.envs.toy_text.cliffwalking")
    cards = module == "gymnasium.envs.toy_text.blackjack"
    if not (module.startswith("gymnasium.envs.classic_control") or mujoco or ale or minatar or grid or cards):
        return None
    wrappers = []
    e = env
    while isinstance(e, gym.Wrapper):
        # counters (a time limit's steps, lives), and the frames a preprocessing keeps (a stack, a max-pool buffer)
        wrappers.append({k: _encode(v) for k, v in vars(e).items() if not k.startswith("__") and _wrapper_state(v)})
        e = e.env
    kinds = (*_STATE_TYPES, list, str) if cards else _STATE_TYPES
    fields = {k: _encode(v) for k, v in vars(base).items() if isinstance(v, kinds) and not k.startswith("_")}
    state = {"wrappers": wrappers, "fields": fields, "rng": base.np_random.bit_generator.state}
    if mujoco:
        state["mujoco"] = _physics_state(base.model, base.data)
    if ale:  # the emulator with its own RNG (sticky actions)
        state["ale"] = base64.b64encode(base.ale.cloneState(include_rng=True).serialize()).decode()
    if minatar:  # the game's fields (positions, timers, lists of enemies) and its RandomState (spawns, sticky actions)
        game = base.game
        state["minatar"] = {"game": {k: _encode(v) for k, v in vars(game).items() if k not in ("env", "random")},
                            "env": {k: _encode(v) for k, v in vars(game.env).items() if k != "random"},
                            "random": _encode(game.random.get_state()),
                            "env_random": _encode(game.env.random.get_state())}
        try:
            json.dumps(state["minatar"])
        except TypeError:  # a field of a kind ascent does not know: not an exact copy
            return None
    return state


def _wrapper_state(v: Any) -> bool:
    if isinstance(v, (bool, int, float, np.ndarray)):
        return True
    return isinstance(v, (list, collections.deque)) and all(isinstance(x, np.ndarray) for x in v)


def _physics_state(model: Any, data: Any) -> dict[str, Any]:
    """Every array of a MuJoCo ``MjData`` that the model sizes, and the time. Not the integration
    state alone (``mj_getState``): an env reads quantities the last step derived (Ant's body
    positions before it steps), and those must be the ones that step left. The arrays sized by
    a step's contacts and constraints (``efc_*``, islands) are left out: the next step builds them
    afresh."""
    import mujoco

    sized = mujoco.MjData(model)  # no contacts yet: a step-sized array is empty here
    arrays = {}
    for name in dir(data):
        value = getattr(data, name, None) if not name.startswith("_") else None
        if isinstance(value, np.ndarray) and value.dtype.names is None:
            if value.shape == getattr(sized, name).shape and value.size:
                arrays[name] = _encode(value)
    return {"time": float(data.time), "arrays": arrays}


def _set_env_state(env: gym.Env, state: dict[str, Any]) -> None:
    e: Any = env
    for w in state["wrappers"]:
        for k, v in w.items():
            setattr(e, k, _decode(v))
        e = e.env
    base: Any = env.unwrapped
    for k, v in state["fields"].items():
        setattr(base, k, _decode(v))
    base.np_random.bit_generator.state = state["rng"]
    if "mujoco" in state:
        for name, value in state["mujoco"]["arrays"].items():
            getattr(base.data, name)[...] = _decode(value)
        base.data.time = state["mujoco"]["time"]
    if "minatar" in state:
        game = base.game
        for k, v in state["minatar"]["game"].items():
            setattr(game, k, _decode(v))
        for k, v in state["minatar"]["env"].items():
            setattr(game.env, k, _decode(v))
        game.random.set_state(_decode(state["minatar"]["random"]))
        game.env.random.set_state(_decode(state["minatar"]["env_random"]))
    if "ale" in state:
        import ale_py

        base.ale.restoreState(ale_py.ALEState(base64.b64decode(state["ale"])))
