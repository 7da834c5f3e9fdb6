"""``ascent.load(run_dir)``: a trained policy with a NumPy-friendly ``act`` and ``value``."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from ascent import rundir
from ascent.checkpoint import load_tensors
from ascent.config import make_config
from ascent.distributions import ActionSpec
from ascent.errors import AscentError
from ascent.policy import ActorCritic

__all__ = ["Agent", "load"]


class Agent:
    """A loaded policy. Observations are raw env observations, one or a batch; Dict, Tuple and
    Discrete observations may be given as the env returns them (or a list of them) and are
    flattened as in training. An agent trained with action masks takes the env's mask with each
    observation: ``action_mask=info["action_mask"]`` (or ``env.action_masks()``; one per row for a
    batch), inside a Dict observation, or already appended as ascent's training env appends it.
    ``make_env()`` gives an env whose observations ``act`` takes as they are (masks appended,
    frames stacked)."""

    def __init__(self, policy: ActorCritic, meta: dict[str, Any], run_dir: Path) -> None:
        self.policy = policy.eval()
        self.meta = meta
        self.run_dir = run_dir
        self.algo: str = meta["algo"]
        self.env_id: str = meta["env_id"]
        self.config = make_config(self.algo, self.env_id, {k: v for k, v in meta["config"].items()
                                                           if k not in ("algo", "env_id")}, preset=None)

    def make_env(self, render_mode: str | None = None) -> Any:
        """One Gymnasium env of the agent's id and env_kwargs as evaluation sees it, whose
        observations ``act`` takes as they come: an Atari game preprocessed (without the
        training-only life-loss terminal and reward clipping), the action mask appended where the
        agent was trained with one, and the frames stacked where it stacked them."""
        import gymnasium as gym

        from ascent.envs import atari, masks
        from ascent.envs.gym_adapter import check_env_id, is_image, observation_layout, policy_env

        check_env_id(self.env_id)  # registers MinAtar and ALE ids from their packages
        name = self.env_id.split(":", 1)[-1]
        kwargs = {**self.config.env_kwargs, **({"render_mode": render_mode} if render_mode else {})}
        if atari.is_atari(name):
            return atari.make(name, False, **kwargs)
        env = gym.make(self.env_id, **kwargs)
        stack = self.config.frame_stack
        mask = masks.trained_source(env, self.env_id) if self.policy.action.masked else None
        space = env.observation_space
        # one frame, as training stacked it (an image's, where the mask comes beside it; else the
        # vector's, None); a Dict flattened only where it is stacked, so act() takes it as it comes
        frame = (observation_layout(space)[1] if stack > 1 and (mask is None or is_image(space)) else None)
        return policy_env(env, self.env_id, mask, bool(self.meta.get("flatten_obs")) and stack > 1, frame, stack)

    def _obs(self, obs: Any, action_mask: Any = None) -> tuple[torch.Tensor, bool]:
        if self.config.frame_stack > 1:  # the stacked frames, as make_env() gives them
            if action_mask is not None:
                raise AscentError("a frame-stacking agent takes make_env()'s stacked observations, which hold their "
                                  "masks; call it without action_mask")
            x = torch.as_tensor(np.asarray(obs, dtype=np.float32))
            return x.reshape(-1, self.policy.obs_dim), x.numel() == self.policy.obs_dim
        if self.policy.action.masked:
            obs = self._with_mask(obs, action_mask)
        elif action_mask is not None:
            raise AscentError(f"this {self.algo} agent was trained without action masks; call it without action_mask")
        if self.meta.get("flatten_obs"):
            obs = self._flatten(obs)
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        image = self.meta.get("image")
        # one observation: a vector, or one image in the env's own shape (a batch has one more axis)
        single = x.ndim == 1 or (image is not None and list(x.shape) == list(image["shape"]))
        return (x.reshape(1, -1) if single else x.reshape(x.shape[0], -1)), single

    def _flatten(self, obs: Any) -> Any:
        """Dict/Tuple/Discrete observations as the env's flat vector (one obs, or a list of them)."""
        import gymnasium as gym

        from ascent.envs.gym_adapter import check_env_id
        from ascent.envs.multi_input import flatten_row

        if not hasattr(self, "_space"):
            check_env_id(self.env_id)
            probe = gym.make(self.env_id)
            self._space = probe.observation_space
            probe.close()
        if isinstance(obs, np.ndarray) and obs.dtype != object and obs.shape[-1:] == (self.policy.obs_dim,):
            return obs  # already flat
        keys = (self.meta.get("image") or {}).get("keys")  # a Dict of images and vectors: their pixels first
        if isinstance(obs, list):
            return np.stack([flatten_row(self._space, keys, o) for o in obs])
        return flatten_row(self._space, keys, obs)

    def _with_mask(self, obs: Any, mask: Any) -> Any:
        """The observation rows with the action mask appended, as the training env gave them."""
        if mask is None and isinstance(obs, np.ndarray) and obs.dtype != object and obs.shape[-1:] == (
                self.policy.obs_dim,):
            return obs  # already appended
        if isinstance(obs, list) or (isinstance(obs, np.ndarray) and obs.ndim == 2 and mask is not None
                                     and np.ndim(mask) == 2):
            rows = [None] * len(obs) if mask is None else list(mask)
            if len(rows) != len(obs):
                raise AscentError(f"{len(obs)} observations and {len(rows)} action masks; give one mask per row")
            return np.stack([self._masked_row(o, m) for o, m in zip(obs, rows)])
        return self._masked_row(obs, mask)

    def _masked_row(self, obs: Any, mask: Any) -> np.ndarray:
        from ascent.envs import masks

        spec = self.policy.action
        if mask is not None and not isinstance(obs, (dict, tuple)):
            row = np.asarray(obs, dtype=np.float32).reshape(-1)
            nvec = spec.nvec if spec.kind == "multi_discrete" else (spec.n,)
            if row.size == self.policy.obs_dim - self.policy.mask_width:  # a vector, as the env flattened it
                return np.concatenate([row, masks.check_mask(mask, nvec, "given to act()")])
            if row.size == self.policy.obs_dim:  # make_env()'s row, which ends in its mask: the mask given replaces it
                return np.concatenate([row[:-self.policy.mask_width], masks.check_mask(mask, nvec, "given to act()")])
        wrapper = self._mask_wrapper()
        if mask is None and isinstance(obs, dict) and masks.MASK_KEY in obs:
            mask = obs[masks.MASK_KEY]
            obs = obs[wrapper._key] if wrapper._key is not None else {k: obs[k] for k in wrapper.inner.spaces}
        if mask is None:
            raise AscentError(f"this {self.algo} agent was trained with action masks: pass the env's mask, "
                              "act(obs, action_mask=info['action_mask']) (or env.action_masks())")
        return np.concatenate([wrapper.flatten(obs), masks.check_mask(mask, wrapper.nvec, "given to act()")])

    def _mask_wrapper(self) -> Any:
        """The training env's mask wrapper (``make_env()``'s, unstacked where ``act`` asks for it),
        for the space of the observation without its mask."""
        if not hasattr(self, "_masker"):
            self._masker = self.make_env()
            self._masker.close()
        return self._masker

    def act(self, obs: Any, deterministic: bool = False, action_mask: Any = None) -> np.ndarray:
        """The env's actions for raw observations (unclipped; envs clip Box actions to their bounds),
        among the actions ``action_mask`` allows where the agent was trained with masks."""
        x, single = self._obs(obs, action_mask)
        a = self.policy.action.to_env(self.policy.act(x, deterministic=deterministic).numpy())
        return a[0] if single else a

    def value(self, obs: Any, action_mask: Any = None) -> np.ndarray:
        if not self.policy.has_critic:
            raise AscentError(f"this {self.algo} agent was trained without a critic (baseline='none')")
        x, single = self._obs(obs, action_mask)
        with torch.no_grad():
            v = self.policy.value(self.policy.obs_norm.normalize(x)).numpy()
        return v[0] if single else v

    def __repr__(self) -> str:
        return f"Agent({self.algo} on {self.env_id}, from {self.run_dir})"


def load(run_dir: str | Path) -> Agent:
    """Load ``run_dir/model.{json,safetensors}`` (or a path to the model files themselves)."""
    path = Path(run_dir)
    if not path.exists() and not path.with_suffix(".safetensors").exists():
        raise AscentError(f"no run directory or model at {path}; give a run directory (the --out of ascent train)")
    seeded = rundir.seed_dirs(path)
    if seeded is not None and not (path / "model.safetensors").exists():
        done = [d for d in seeded if (d / "model.safetensors").exists()]
        raise AscentError(f"{path} is a multi-seed run; give one seed's run directory"
                          + (f", e.g. {done[0]}" if done else " (none has finished yet)"))
    if path.is_dir():
        from ascent.text.train import is_text_run

        if is_text_run(path):
            raise AscentError(f"{path} is a text run: ascent eval {path} evaluates it; loading and export are for "
                              "control policies (its model loads with ascent.text.load_text_model)")
    stem = path / "model" if path.is_dir() else path.with_suffix("")
    tensors, meta = load_tensors(stem, "model")
    bad = _bad_metadata(meta)
    if bad:
        raise AscentError(f"model in {path} has bad metadata ({bad}); it was altered or damaged; retrain or restore it")
    cfg = make_config(meta["algo"], meta["env_id"], {k: v for k, v in meta["config"].items()
                                                     if k not in ("algo", "env_id")}, preset=None)
    try:
        action = ActionSpec.from_dict(meta["action"])
        from ascent.build import build_policy

        policy = build_policy(cfg, meta["obs_dim"], action, meta.get("image"))
        policy.load_state_dict(tensors)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise AscentError(f"model in {path} is inconsistent with its metadata ({str(e).splitlines()[0]})") from None
    for name, t in tensors.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise AscentError(f"model in {path} has non-finite weights ({name}); retrain, or load an earlier checkpoint")
    return Agent(policy, meta, stem.parent)


def _bad_metadata(meta: dict[str, Any]) -> str:
    """What is wrong with a model's metadata, or ""."""
    checks = [
        (isinstance(meta.get("algo"), str), "algo"),
        (isinstance(meta.get("env_id"), str), "env_id"),
        (isinstance(meta.get("obs_dim"), int) and not isinstance(meta.get("obs_dim"), bool)
         and 0 < meta["obs_dim"] < 2**31, "obs_dim"),
        (isinstance(meta.get("action"), dict), "action"),
        (isinstance(meta.get("config"), dict), "config"),
        (meta.get("image") is None or isinstance(meta.get("image"), dict), "image"),
    ]
    for ok, key in checks:
        if not ok:
            return f"{key}: {meta.get(key)!r}"
    return ""
