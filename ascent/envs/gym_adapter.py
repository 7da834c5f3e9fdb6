"""Gymnasium vector envs behind the BatchedEnv protocol (same-step autoreset, final observations)."""

from __future__ import annotations

import importlib
import os
import signal
import sys
from typing import Any, Callable

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode

from ascent.distributions import ActionSpec
from ascent.envs import Step, atari
from ascent.errors import AscentError, suggest
from ascent.networks import image_layout

__all__ = ["GymnasiumVecEnv", "action_spec", "check_env_id", "observation_layout", "is_image"]


# Env namespaces whose ids register on importing a package: (the package, its registration, the extra)
_NAMESPACES = {
    "MinAtar/": ("minatar.gym", "register_envs", "minatar"),
    "ALE/": ("ale_py", None, "atari"),
    "NoFrameskip-v4": ("ale_py", None, "atari"),  # a suffix: the v4 Atari ids
}


def _register_namespace(env_id: str) -> None:
    """Register the envs of ``env_id``'s namespace (MinAtar, ALE) from their package, once."""
    for prefix, (module, register, extra) in _NAMESPACES.items():
        if (env_id.startswith(prefix) or env_id.endswith(prefix)) and env_id not in gym.registry:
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
    except Exception as e:  # noqa: BLE001 - the user's env or kwargs: one line, not a traceback
        raise AscentError(f"making env {env_id} raised {type(e).__name__}: {e}") from None
    if not isinstance(env, gym.Env):
        raise AscentError(f"the env factory for {env_id} returned {type(env).__name__}, not a gymnasium.Env; "
                          "give env=lambda: gym.make(...)")
    return env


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
        if int(space.start) != 0:
            raise AscentError(f"unsupported action space {space}: a Discrete action space must start at 0")
        return ActionSpec("discrete", n=int(space.n))
    if isinstance(space, gym.spaces.MultiDiscrete):
        if space.nvec.ndim != 1 or np.any(space.start != 0):
            raise AscentError(f"unsupported action space {space}; ascent supports a flat MultiDiscrete starting at 0")
        return ActionSpec("multi_discrete", nvec=tuple(int(k) for k in space.nvec))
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


def is_image(space: gym.Space) -> bool:
    """A uint8 Box of 2 or 3 dimensions (H x W, H x W x C or C x H x W), as SB3 treats images, or a
    bool Box of 3 (binary feature planes, as MinAtar's 10 x 10 x C frames)."""
    if not isinstance(space, gym.spaces.Box):
        return False
    return (space.dtype == np.uint8 and len(space.shape) in (2, 3)) or (space.dtype == np.bool_ and len(space.shape) == 3)


def observation_layout(space: gym.Space) -> tuple[int, dict | None, bool]:
    """(flat observation width, image description or None, whether each obs must be flattened).

    Box observations are used as they are (reshaped to a vector); Dict, Tuple, Discrete,
    MultiDiscrete and MultiBinary ones are flattened by Gymnasium's ``flatten`` (Discrete parts
    one-hot, Dict keys in sorted order); images (uint8, or bool planes) keep their shape for the CNN
    encoder.
    """
    if is_image(space):
        shape = tuple(space.shape or ())
        scale = 255.0 if space.dtype == np.uint8 else 1.0  # what the encoder divides by: pixels, or bits
        return int(np.prod(shape)), {"shape": list(shape), "layout": image_layout(shape), "scale": scale}, False
    if isinstance(space, gym.spaces.Box):
        return int(np.prod(space.shape)), None, False
    if _flattenable(space):
        return int(gym.spaces.flatdim(space)), None, True
    raise AscentError(
        f"unsupported observation space {space}; ascent supports Box (vectors or uint8 images), Discrete, "
        "MultiDiscrete, MultiBinary, and Dict/Tuple of those"
    )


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
            self.obs_dim, self.image, flatten = observation_layout(probe.observation_space)
            self.action = action_spec(probe.action_space)
            self.reports_games = atari.reports_games(probe)
        finally:
            probe.close()
        self.reward_threshold = None if spec is None else spec.reward_threshold
        self.max_episode_steps = None if spec is None else spec.max_episode_steps

        def make_flat() -> gym.Env:
            env = make_one()
            return gym.wrappers.FlattenObservation(env) if flatten else env

        trainer = os.getpid()

        def make_in_worker() -> gym.Env:
            # A SIGTERM to the whole process group (kill -- -PGID, a scheduler's stop) must reach
            # the trainer only: it checkpoints, then closes the workers. A worker killed by it
            # first would break the env's pipe mid-step and lose everything since the last
            # checkpoint. A worker still ends when the trainer dies: its pipe closes. Gymnasium
            # also calls this once in the trainer itself (a probe of the spaces): not there.
            if os.getpid() != trainer:
                signal.signal(signal.SIGTERM, signal.SIG_IGN)
            return make_flat()

        if vector_mode == "sync":
            self.vec: Any = gym.vector.SyncVectorEnv([make_flat] * num_envs, autoreset_mode=AutoresetMode.SAME_STEP)
        else:
            self.vec = gym.vector.AsyncVectorEnv([make_in_worker] * num_envs, autoreset_mode=AutoresetMode.SAME_STEP)
        self.vector_mode = vector_mode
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
        try:
            obs, _ = self.vec.reset(seed=seed)  # type: ignore[arg-type]  # a list seeds env i with seed[i]
        except AscentError:
            raise
        except Exception as e:  # noqa: BLE001 - the user's env: one line, not its traceback
            if self.writes_arrays:  # find the sub-env whose reset does not fit its space
                for i, env in enumerate(self.vec.envs):  # type: ignore[attr-defined]
                    self._check_observation(self._call(env.reset, None, 0, i)[0], 0, i, "reset observation")
            raise AscentError(f"env {self.env_id} raised {type(e).__name__} in reset(): {e}") from None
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
            next_raw = raw
            if self.reports_games:
                # a game ends on a step that also ends the learner's episode: in SAME_STEP mode that
                # step's own info is the vector env's final_info (its info is the reset's)
                final = info.get("final_info", {})
                if "_game_score" in final:
                    self._games += [(float(final["game_score"][i]), int(final["game_length"][i]))
                                    for i in np.flatnonzero(final["_game_score"])]
            if "_final_obs" in info:
                mask = info["_final_obs"]
                if mask.any():
                    next_raw = np.array(raw, dtype=np.float32, copy=True)
                    for i in np.flatnonzero(mask):
                        next_raw[i] = info["final_obs"][i]
            self._steps += 1
            obs = np.asarray(raw, dtype=np.float32).reshape(n, -1)
            next_obs = np.asarray(next_raw, dtype=np.float32).reshape(n, -1)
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
        return a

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
        observations, rewards, ends, limits = [], [], [], []
        final = []
        step = self._steps + 1
        i, what = 0, "step"
        try:  # one handler around the loop: the user's env raising becomes one line naming it
            for i, (env, action) in enumerate(zip(self.vec.envs, self._env_actions(actions))):  # type: ignore[attr-defined]
                what = "step"
                o, r, te, tr, info = env.step(action)
                if step == 1:
                    self._check_step(o, r, te, tr, step, i)
                if "game_score" in info and self.reports_games:
                    self._games.append((float(info["game_score"]), int(info["game_length"])))
                rewards.append(r)
                ends.append(te)
                limits.append(tr)
                if te or tr:
                    final.append((i, o))
                    what = "reset"
                    o, _ = env.reset()
                observations.append(o)
        except AscentError:
            raise
        except Exception as e:  # noqa: BLE001 - the user's env: one line, not its traceback
            raise AscentError(f"env {self.env_id} raised {type(e).__name__} in {what}() at step {step} "
                              f"(env index {i}): {e}") from None
        # through the sub-envs' own shape, cast to float32 as ``np.asarray(obs, np.float32)`` would
        try:
            obs.reshape(self._obs_shape)[:] = observations
        except (ValueError, TypeError):
            for i, o in enumerate(observations):
                self._check_observation(o, step, i)
            raise
        next_obs[:] = obs
        for i, o in final:
            next_obs[i] = np.asarray(o, dtype=np.float32).reshape(-1)
        reward[:] = rewards  # each float rounds to float32 as the float64 array's cast would
        terminated[:] = ends
        truncated[:] = limits
        self._steps += 1
        if check:
            self._check_finite(next_obs, reward)

    def _call(self, fn: Any, arg: Any, step: int, i: int) -> Any:
        """A sub-env's step or reset; what it raises becomes one line naming the env and the step."""
        try:
            return fn(arg) if arg is not None else fn()
        except AscentError:
            raise
        except Exception as e:  # noqa: BLE001 - the user's env: one line, not its traceback
            what = getattr(fn, "__name__", "step")
            raise AscentError(f"env {self.env_id} raised {type(e).__name__} in {what}() at step {step} "
                              f"(env index {i}): {e}") from None

    def _check_observation(self, o: Any, step: int, i: int, field: str = "observation") -> None:
        space = self.vec.single_observation_space
        arr = np.asarray(o)
        if arr.dtype.kind not in "biuf":
            raise AscentError(f"env {self.env_id} returned {_a(field)} of dtype {arr.dtype} at step {step} "
                              f"(env index {i}); its observation_space declares {space}")
        if arr.shape != space.shape:
            raise AscentError(f"env {self.env_id} returned {_a(field)} of shape {arr.shape} at step {step} "
                              f"(env index {i}); its observation_space declares shape {space.shape}")

    def _check_step(self, o: Any, r: Any, te: Any, tr: Any, step: int, i: int) -> None:
        """The first step's outputs against the declared spaces and types (once: it costs a few µs)."""
        self._check_observation(o, step, i)
        if isinstance(r, (bool, np.bool_)) or not isinstance(r, (int, float, np.integer, np.floating)):
            raise AscentError(f"env {self.env_id} returned a reward of type {type(r).__name__} ({r!r}) at step "
                              f"{step} (env index {i}); a reward is a number")
        for name, flag in (("terminated", te), ("truncated", tr)):
            if not isinstance(flag, (bool, np.bool_)):
                raise AscentError(f"env {self.env_id} returned {name}={flag!r} ({type(flag).__name__}) at step "
                                  f"{step} (env index {i}); it must be a bool")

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
        if self.vector_mode != "sync":
            return None
        states = []
        for env in self.vec.envs:  # type: ignore[attr-defined]  # a SyncVectorEnv (checked above)
            s = _env_state(env)
            if s is None:
                return None
            states.append(s)
        return {"envs": states, "steps": self._steps}

    def set_state(self, state: dict[str, Any]) -> None:
        for env, s in zip(self.vec.envs, state["envs"]):  # type: ignore[attr-defined]
            _set_env_state(env, s)
        self._steps = state["steps"]

    def close(self) -> None:
        self.vec.close()


def _encode(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return {"ndarray": v.tolist(), "dtype": str(v.dtype)}
    if isinstance(v, tuple):
        return {"tuple": [_encode(x) for x in v]}
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def _decode(v: Any) -> Any:
    if isinstance(v, dict) and "ndarray" in v:
        return np.asarray(v["ndarray"], dtype=v["dtype"])
    if isinstance(v, dict) and "tuple" in v:
        return tuple(_decode(x) for x in v["tuple"])
    return v


def _env_state(env: gym.Env) -> dict[str, Any] | None:
    base = env.unwrapped
    if not base.__class__.__module__.startswith("gymnasium.envs.classic_control"):
        return None
    wrappers = []
    e = env
    while isinstance(e, gym.Wrapper):
        wrappers.append({k: _encode(v) for k, v in vars(e).items() if k.startswith("_") and isinstance(v, (bool, int, float)) and not k.startswith("__")})
        e = e.env
    fields = {k: _encode(v) for k, v in vars(base).items() if isinstance(v, _STATE_TYPES) and not k.startswith("_")}
    return {"wrappers": wrappers, "fields": fields, "rng": base.np_random.bit_generator.state}


def _set_env_state(env: gym.Env, state: dict[str, Any]) -> None:
    e: Any = env
    for w in state["wrappers"]:
        for k, v in w.items():
            setattr(e, k, _decode(v))
        e = e.env
    base = env.unwrapped
    for k, v in state["fields"].items():
        setattr(base, k, _decode(v))
    base.np_random.bit_generator.state = state["rng"]
