"""Training configurations: one dataclass per algorithm, presets as TOML files of field values.

Resolution order, later wins: the algorithm's defaults, the preset for (algorithm, env) when
one exists, ``--set key=value`` overrides, then explicit arguments (seed, steps, ...). Every run
writes the resolved config as ``config.toml``; ``ascent train --config config.toml`` reruns it.

``ASCENT_MAX_STEPS=N`` in the environment caps every new run's step budget at N (and an episode
budget at N / 50, and ``eval_every`` at N, so a capped run still evaluates), and a resume's
extension at N more steps: for smoke-testing scripts and docs.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
import textwrap
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, ClassVar

import tomllib

from ascent.errors import AscentError, suggest

__all__ = [
    "Config",
    "ReinforceConfig",
    "A2CConfig",
    "PPOConfig",
    "TRPOConfig",
    "CONFIGS",
    "make_config",
    "fresh_config",
    "load_preset",
    "to_toml",
    "describe",
    "describe_for_env",
    "shipped_presets",
]


def _doc(text: str) -> dict[str, str]:
    return {"doc": text}


@dataclass
class Config:
    """Fields shared by every algorithm. Numbers that switch a feature use 0 for "off"."""

    algo: ClassVar[str] = ""
    rollout: ClassVar[str] = "steps"  # "steps": fixed [T, N] chunks; "episodes": complete episodes

    env_id: str = field(default="CartPole-v1", metadata=_doc("Gymnasium id, or 'module:EnvName-vN'"))
    env_kwargs: dict[str, Any] = field(default_factory=dict,
                                       metadata=_doc("keyword arguments for gym.make (env parameters)"))
    seed: int = field(default=0, metadata=_doc("seeds torch, numpy, Python and the environments"))
    total_steps: int = field(default=1_000_000, metadata=_doc("stop after this many env steps"))
    total_episodes: int = field(default=0, metadata=_doc("stop after this many episodes (0: no limit)"))
    target_return: float | None = field(
        default=None, metadata=_doc("stop when the 100-episode average reaches it (unset: the env's registered "
                                    "threshold; inf: train to the budget)")
    )
    num_envs: int = field(default=1, metadata=_doc("parallel environments"))
    num_steps: int = field(default=2048, metadata=_doc("steps per env per update (rollout length T)"))
    vector_mode: str = field(default="sync", metadata=_doc("'sync' or 'async' (a process per env)"))
    env_workers: int = field(
        default=1, metadata=_doc("processes that step a sync vector env's envs, the trainer first among them "
                                 "(1: all in the trainer; 0: one per CPU core, at most num_envs); the "
                                 "results are the same for any number")
    )
    env_backend: str = field(
        default="gymnasium", metadata=_doc("'gymnasium', or 'torch' for ascent's native batched envs")
    )
    gamma: float = field(default=0.99, metadata=_doc("discount factor"))
    lr: float = field(default=3e-4, metadata=_doc("learning rate (Adam unless the algorithm says)"))
    hidden_sizes: list[int] = field(default_factory=lambda: [64, 64], metadata=_doc("MLP widths"))
    critic_hidden_sizes: list[int] = field(default_factory=list, metadata=_doc(
        "the critic's MLP widths where they differ from the actor's (SB3's net_arch=dict(pi=[...], vf=[...])); "
        "[]: hidden_sizes for both"))
    activation: str = field(default="tanh", metadata=_doc("'tanh', 'relu' or 'elu'"))
    normalize_obs: bool = field(default=False, metadata=_doc("running mean/std observation normalisation"))
    weight_init: str = field(default="orthogonal", metadata=_doc(
        "'orthogonal' (gain sqrt 2; 0.01 policy and 1 value outputs), 'torch' (PyTorch's default; SB3's "
        "ortho_init=false, which is read as this) or 'lecun' (flax's default, as the JAX baselines start)"))
    share_encoder: bool = field(default=False, metadata=_doc(
        "image observations: one CNN for actor and critic (the value loss then shapes the policy's features)"))
    image_encoder: str = field(default="cnn", metadata=_doc(
        "image observations: 'cnn' (convolutions sized to the frame), or 'flatten' (the scaled frame straight "
        "to the MLP, as gymnax-blines' MinAtar agents)"))
    frame_stack: int = field(default=0, metadata=_doc(
        "stack each observation with the N - 1 before it, oldest first, for an env whose one observation does not "
        "show the whole state: vectors end to end, images along their channels (as SB3's VecFrameStack); 0: off "
        "(Atari's preprocessing stacks 4 already)"))
    action_masks: bool = field(default=True, metadata=_doc(
        "use the env's action mask where it gives one (info['action_mask'], an action_masks() method, or a Dict "
        "observation's 'action_mask'): a masked action has probability 0 (Discrete and MultiDiscrete actions)"))
    scale_rewards: bool = field(default=False, metadata=_doc("divide rewards by running std of the return"))
    ent_coef: float = field(default=0.0, metadata=_doc("entropy bonus coefficient"))
    vf_coef: float = field(default=0.5, metadata=_doc("value-loss coefficient"))
    max_grad_norm: float = field(default=0.5, metadata=_doc("gradient-norm clip (0: off)"))
    log_std_init: float = field(default=0.0, metadata=_doc("initial log-std of a Gaussian policy"))
    checkpoint_every: int = field(default=0, metadata=_doc("checkpoint every N updates (0: only at the end)"))
    backend: str = field(default="local", metadata=_doc("'local', or 'ray' for rollout workers on Ray"))
    workers: int = field(default=2, metadata=_doc("Ray rollout workers (num_envs is split over them)"))
    ray_address: str = field(default="", metadata=_doc("Ray cluster to join ('auto' or an address); '' starts one"))
    ray_restart_timeout: float = field(
        default=120.0, metadata=_doc("seconds a dead Ray worker may take to come back before the run stops"))
    tensorboard: bool = field(default=False, metadata=_doc("also write TensorBoard event files to RUN_DIR/tb"))
    wandb: bool = field(default=False, metadata=_doc("also log to Weights & Biases (WANDB_MODE=offline: on disk)"))
    wandb_project: str = field(default="", metadata=_doc("the W&B project ('' : ascent)"))
    diagnose_every: int = field(default=0, metadata=_doc("gradient diagnostics every N updates (0: off)"))
    diagnose_batches: int = field(default=10, metadata=_doc("batches per diagnosis"))
    diagnose_episodes: int = field(default=8, metadata=_doc("complete episodes per diagnosis batch"))
    eval_every: int = field(default=0, metadata=_doc("evaluate the policy every N env steps on a fresh env, into "
                                                     "evaluations.csv; not counted as training time (0: off)"))
    eval_episodes: int = field(default=10, metadata=_doc("episodes per evaluation (eval_every)"))
    eval_deterministic: bool = field(default=True, metadata=_doc("evaluate with the policy's mode (false: sampled "
                                                                 "actions)"))
    torch_threads: int = field(default=1, metadata=_doc("torch intra-op threads; 1 is fastest for small nets"))
    update_threads: int = field(default=0, metadata=_doc("torch intra-op threads for the update, while the envs "
                                                         "wait (0: torch_threads; -1: every core this run may use)"))
    device: str = field(default="cpu", metadata=_doc("'cpu', 'cuda' or 'auto'"))

    @property
    def batch_size(self) -> int:
        """Transitions per update for fixed-length rollouts."""
        return self.num_envs * self.num_steps

    def checks(self) -> list[tuple[bool, str]]:
        """(ok, message) pairs; a failed one becomes a one-line AscentError."""
        return [
            (0 <= self.seed < 2**32, f"seed={self.seed} must be in [0, 2**32 - 1]"),
            (0.0 <= self.gamma <= 1.0, f"gamma={self.gamma} must be in [0, 1]"),
            (self.lr > 0 and math.isfinite(self.lr), f"lr={self.lr} must be a positive number"),
            (self.num_envs >= 1, f"num_envs={self.num_envs} must be at least 1"),
            (self.num_steps >= 1, f"num_steps={self.num_steps} must be at least 1"),
            (self.frame_stack >= 0, f"frame_stack={self.frame_stack} must be 0 (off) or the frames to stack"),
            (self.total_steps >= 1, f"total_steps={self.total_steps} must be at least 1"),
            (self.total_episodes >= 0, f"total_episodes={self.total_episodes} must be >= 0"),
            (self.vector_mode in ("sync", "async"), f"vector_mode={self.vector_mode!r}: use 'sync' or 'async'"),
            (0 <= self.env_workers <= self.num_envs,
             f"env_workers={self.env_workers} must be between 0 (one per core) and num_envs={self.num_envs}"),
            (self.env_workers <= 1 or self.vector_mode == "sync",
             f"env_workers={self.env_workers} splits a sync vector env; vector_mode='async' gives every env its "
             "own process already: set env_workers=1"),
            (self.env_workers <= 1 or self.backend == "local",
             f"env_workers={self.env_workers} splits the vector env of one machine; with backend='ray' each Ray "
             "worker steps its own envs: set env_workers=1"),
            (
                self.env_backend in ("gymnasium", "torch"),
                f"env_backend={self.env_backend!r}: use 'gymnasium' or 'torch'",
            ),
            (self.activation in ("tanh", "relu", "elu"), f"activation={self.activation!r}: use tanh, relu or elu"),
            (self.weight_init in ("orthogonal", "torch", "lecun"),
             f"weight_init={self.weight_init!r}: use 'orthogonal', 'torch' or 'lecun'"),
            (self.image_encoder in ("cnn", "flatten"), f"image_encoder={self.image_encoder!r}: use 'cnn' or 'flatten'"),
            (all(h >= 1 for h in self.hidden_sizes),  # []: the heads straight on the inputs (or a CNN's features)
             f"hidden_sizes={self.hidden_sizes} must be a list of positive widths"),
            (all(h >= 1 for h in self.critic_hidden_sizes),
             f"critic_hidden_sizes={self.critic_hidden_sizes} must be a list of positive widths ([]: hidden_sizes)"),
            (self.ent_coef >= 0, f"ent_coef={self.ent_coef} must be >= 0"),
            (self.vf_coef >= 0, f"vf_coef={self.vf_coef} must be >= 0"),
            (self.max_grad_norm >= 0, f"max_grad_norm={self.max_grad_norm} must be >= 0 (0 turns it off)"),
            (self.checkpoint_every >= 0, f"checkpoint_every={self.checkpoint_every} must be >= 0"),
            (self.backend in ("local", "ray"), f"backend={self.backend!r}: use 'local' or 'ray'"),
            (self.workers >= 1, f"workers={self.workers} must be at least 1"),
            (self.ray_restart_timeout > 0, f"ray_restart_timeout={self.ray_restart_timeout} must be > 0"),
            (self.diagnose_every >= 0, f"diagnose_every={self.diagnose_every} must be >= 0"),
            (self.diagnose_batches >= 2, f"diagnose_batches={self.diagnose_batches} must be >= 2"),
            (self.diagnose_episodes >= 1, f"diagnose_episodes={self.diagnose_episodes} must be >= 1"),
            (self.eval_every >= 0, f"eval_every={self.eval_every} must be >= 0 (0 turns it off)"),
            (self.eval_episodes >= 1, f"eval_episodes={self.eval_episodes} must be >= 1"),
            (self.torch_threads >= 1, f"torch_threads={self.torch_threads} must be at least 1"),
            (self.update_threads >= -1, f"update_threads={self.update_threads}: use a count, 0 (torch_threads) "
                                        "or -1 (every core)"),
            (self.device in ("cpu", "cuda", "auto") or self.device.startswith("cuda:"),
             f"device={self.device!r}: use cpu, cuda or auto"),
        ]

    def validate(self) -> None:
        for ok, message in self.checks():
            if not ok:
                raise AscentError(f"bad config: {message}")


@dataclass
class ReinforceConfig(Config):
    """REINFORCE: Monte Carlo reward-to-go over complete episodes, optional learned baseline."""

    algo: ClassVar[str] = "reinforce"
    rollout: ClassVar[str] = "episodes"

    episodes_per_update: int = field(default=1, metadata=_doc("complete episodes per gradient step"))
    baseline: str = field(default="value", metadata=_doc("'value' (learned V(s)) or 'none'"))
    normalize: str = field(
        default="advantages", metadata=_doc("'advantages', 'returns' (the seed's choice) or 'none'")
    )
    bootstrap_truncated: bool = field(
        default=False, metadata=_doc("at a time limit, add gamma*V(final obs) to the last reward")
    )
    lr: float = 1e-3
    hidden_sizes: list[int] = field(default_factory=lambda: [128])
    activation: str = "relu"
    max_grad_norm: float = 0.0
    total_episodes: int = 1000

    def __post_init__(self) -> None:
        # One env per episode of the batch: the batch is their first complete episodes.
        self.num_envs = self.episodes_per_update

    def checks(self) -> list[tuple[bool, str]]:
        # Own checks first: num_envs is derived from episodes_per_update, so name the field set.
        return [
            (self.episodes_per_update >= 1, f"episodes_per_update={self.episodes_per_update} must be >= 1"),
            (self.baseline in ("value", "none"), f"baseline={self.baseline!r}: use 'value' or 'none'"),
            (self.normalize in ("advantages", "returns", "none"),
             f"normalize={self.normalize!r}: use 'advantages', 'returns' or 'none'"),
            (not (self.bootstrap_truncated and self.baseline == "none"),
             "bootstrap_truncated needs baseline='value'"),
        ] + super().checks()


_ANNEAL_LR = "decay lr linearly to 0 over total_steps (SB3's lin_ schedules)"


class _LinearLr:
    """``lr_at`` for the configs with an ``anneal_lr`` field (A2C, PPO)."""

    lr: float
    anneal_lr: bool

    def lr_at(self, progress: float) -> float:
        """The learning rate at ``progress`` (the fraction of total_steps done)."""
        return self.lr * (1.0 - progress) if self.anneal_lr else self.lr


@dataclass
class A2CConfig(_LinearLr, Config):
    """Synchronous advantage actor-critic: one gradient step per n-step rollout."""

    algo: ClassVar[str] = "a2c"

    num_envs: int = 8
    num_steps: int = 5
    gae_lambda: float = field(default=1.0, metadata=_doc("GAE lambda: 0 is the one-step TD error, 1 the n-step "
                                                          "return minus V(s); between trades bias for variance"))
    lr: float = 7e-4
    optimizer: str = field(default="rmsprop", metadata=_doc("'rmsprop' (as A2C's paper) or 'adam'"))
    normalize_advantages: bool = field(default=False, metadata=_doc("standardise advantages per batch"))
    anneal_lr: bool = field(default=False, metadata=_doc(_ANNEAL_LR))

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            (0.0 <= self.gae_lambda <= 1.0, f"gae_lambda={self.gae_lambda} must be in [0, 1]"),
            (self.optimizer in ("rmsprop", "adam"), f"optimizer={self.optimizer!r}: use 'rmsprop' or 'adam'"),
        ]


@dataclass
class PPOConfig(_LinearLr, Config):
    """PPO with the clipped surrogate objective."""

    algo: ClassVar[str] = "ppo"

    minibatch_size: int = field(default=64, metadata=_doc("transitions per minibatch"))
    epochs: int = field(default=10, metadata=_doc("passes over each batch"))
    clip_range: float = field(default=0.2, metadata=_doc("epsilon of the clipped ratio"))
    clip_range_vf: float = field(default=0.0, metadata=_doc("value clipping range (0: off)"))
    target_kl: float = field(default=0.0, metadata=_doc("stop the epochs once approx KL exceeds it (0: off)"))
    gae_lambda: float = field(default=0.95, metadata=_doc("GAE lambda: 0 is the one-step TD error, 1 the Monte "
                                                           "Carlo return minus V(s); between trades bias for variance"))
    normalize_advantages: bool = field(default=True, metadata=_doc("standardise advantages to zero mean, unit "
                                                                   "std (per minibatch in PPO, per batch in TRPO)"))
    anneal_lr: bool = field(default=False, metadata=_doc(_ANNEAL_LR))
    anneal_clip: bool = field(default=False, metadata=_doc("decay clip_range linearly to 0"))

    def clip_at(self, progress: float) -> float:
        """The clip range epsilon at ``progress``."""
        return self.clip_range * (1.0 - progress) if self.anneal_clip else self.clip_range

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            (self.minibatch_size >= 1, f"minibatch_size={self.minibatch_size} must be >= 1"),
            (self.minibatch_size < 1 or self.batch_size % self.minibatch_size == 0,
             f"batch num_envs*num_steps={self.batch_size} does not divide into minibatch_size="
             f"{self.minibatch_size}; pick a minibatch_size that divides it"),
            (self.epochs >= 1, f"epochs={self.epochs} must be >= 1"),
            (self.clip_range > 0, f"clip_range={self.clip_range} must be > 0"),
            (self.clip_range_vf >= 0, f"clip_range_vf={self.clip_range_vf} must be >= 0"),
            (self.target_kl >= 0, f"target_kl={self.target_kl} must be >= 0"),
            (0.0 <= self.gae_lambda <= 1.0, f"gae_lambda={self.gae_lambda} must be in [0, 1]"),
        ]


@dataclass
class TRPOConfig(Config):
    """TRPO: natural-gradient step within a KL trust region, critic fitted separately."""

    algo: ClassVar[str] = "trpo"

    lr: float = field(default=1e-3, metadata=_doc("critic learning rate (the policy step is set by max_kl)"))
    max_kl: float = field(default=0.01, metadata=_doc("trust-region radius on the mean KL of the whole action "
                                                      "distribution (sb3-contrib's target_kl is per action "
                                                      "dimension: max_kl = target_kl x action dims)"))
    cg_iters: int = field(default=15, metadata=_doc("conjugate-gradient iterations"))
    cg_damping: float = field(default=0.1, metadata=_doc("damping added to the Fisher-vector product "
                                                          "(sb3-contrib's x action dims, as for max_kl)"))
    line_search_steps: int = field(default=10, metadata=_doc("backtracking steps"))
    line_search_shrink: float = field(default=0.8, metadata=_doc("step shrink factor per backtrack"))
    critic_epochs: int = field(default=10, metadata=_doc("critic passes per batch"))
    minibatch_size: int = field(default=128, metadata=_doc("critic minibatch size"))
    gae_lambda: float = field(default=0.95, metadata=_doc("GAE lambda: 0 is the one-step TD error, 1 the Monte "
                                                           "Carlo return minus V(s); between trades bias for variance"))
    normalize_advantages: bool = field(default=True, metadata=_doc("standardise advantages to zero mean, unit "
                                                                   "std (per minibatch in PPO, per batch in TRPO)"))

    def checks(self) -> list[tuple[bool, str]]:
        return super().checks() + [
            (self.max_kl > 0, f"max_kl={self.max_kl} must be > 0"),
            (self.cg_iters >= 1, f"cg_iters={self.cg_iters} must be >= 1"),
            (self.cg_damping >= 0, f"cg_damping={self.cg_damping} must be >= 0"),
            (0 < self.line_search_shrink < 1, f"line_search_shrink={self.line_search_shrink} must be in (0, 1)"),
            (self.line_search_steps >= 1, f"line_search_steps={self.line_search_steps} must be >= 1"),
            (self.critic_epochs >= 1, f"critic_epochs={self.critic_epochs} must be >= 1"),
            (self.minibatch_size >= 1, f"minibatch_size={self.minibatch_size} must be >= 1"),
            (self.minibatch_size < 1 or self.batch_size % self.minibatch_size == 0,
             f"batch num_envs*num_steps={self.batch_size} does not divide into minibatch_size="
             f"{self.minibatch_size}; pick a minibatch_size that divides it"),
            (0.0 <= self.gae_lambda <= 1.0, f"gae_lambda={self.gae_lambda} must be in [0, 1]"),
        ]


CONFIGS: dict[str, type[Config]] = {
    c.algo: c for c in (ReinforceConfig, A2CConfig, PPOConfig, TRPOConfig)
}


def _memory_bytes() -> int:
    """What this machine can give a run: MemAvailable, else the physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 2**40


def check_sizes(cfg: Config, obs_dim: int, action_dim: int, memory: int | None = None) -> None:
    """Refuse, before anything is allocated, a rollout or network whose buffers cannot fit in memory."""
    memory = _memory_bytes() if memory is None else memory
    gib = 2**30

    def parameters(hidden: list[int], out: int) -> int:
        widths = [obs_dim, *hidden]
        return sum(a * b + b for a, b in zip(widths, widths[1:])) + widths[-1] * out + out

    actor = parameters(cfg.hidden_sizes, max(action_dim, 1))
    critic = parameters(cfg.critic_hidden_sizes, 1) if cfg.critic_hidden_sizes else actor
    # weights, gradients, two optimiser moments and a copy, for actor and critic, in float32
    network = (actor + critic) * 4 * 5
    if network > memory:
        raise AscentError(f"bad config: hidden_sizes={cfg.hidden_sizes} needs ~{network / gib:,.1f} GiB for the "
                          f"networks and their optimiser state, more than the {memory / gib:,.1f} GiB available; "
                          "use smaller widths")
    if cfg.rollout == "steps":
        rows = cfg.num_envs * cfg.num_steps
        # observations and next observations, action, and ~10 scalars a step, float32; activations of a batch
        rollout = rows * 4 * (2 * obs_dim + action_dim + 10) + rows * 4 * 3 * max(cfg.hidden_sizes, default=1)
        if rollout > memory:
            raise AscentError(f"bad config: num_envs*num_steps={rows:,} needs ~{rollout / gib:,.1f} GiB of rollout "
                              f"buffers, more than the {memory / gib:,.1f} GiB available; lower num_steps or num_envs")


def config_class(algo: str) -> type[Config]:
    if algo not in CONFIGS:
        raise AscentError(f"unknown algorithm {algo!r}{suggest(algo, CONFIGS)}; choose one of {', '.join(CONFIGS)}")
    return CONFIGS[algo]


def _field_types(cls: type[Config]) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


SB3_NAMES = {
    # the names Stable-Baselines3 (and the zoo's hyperparameter files) use, and ascent's
    "learning_rate": "lr", "n_steps": "num_steps", "batch_size": "minibatch_size", "n_epochs": "epochs",
    "n_envs": "num_envs", "n_timesteps": "total_steps", "total_timesteps": "total_steps",
    "normalize_advantage": "normalize_advantages", "cg_max_steps": "cg_iters", "n_critic_updates": "critic_epochs",
    "net_arch": "hidden_sizes", "activation_fn": "activation", "normalize": "normalize_obs",
    "use_rms_prop": "optimizer",
}


def _recordable(key: str, value: Any) -> Any:
    """``value`` as config.toml records it and a resume reads it back (a tuple or NumPy array as a
    list, a NumPy number as a Python one), so that a fresh and a resumed run see the same values;
    AscentError for what TOML cannot hold."""
    if type(value).__module__ == "numpy" and hasattr(value, "tolist"):
        value = value.tolist()
    if isinstance(value, dict):
        return {str(k): _recordable(key, v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_recordable(key, v) for v in value]
    if isinstance(value, (bool, int, float, str)):
        return value
    hint = "leave it out for its default" if value is None else "give numbers, strings, booleans, lists or tables"
    raise AscentError(f"bad value in {key}: {value!r} ({type(value).__name__}) cannot be recorded in the run's "
                      f"config.toml; {hint}")


def _coerce(cls: type[Config], key: str, value: Any) -> Any:
    """Check ``value`` against the field's type; strings from the command line are parsed as TOML."""
    types = _field_types(cls)
    if key not in types:
        if SB3_NAMES.get(key) in types:
            critic = " and a critic of its own widths critic_hidden_sizes (SB3's vf)" if key == "net_arch" else ""
            raise AscentError(f"unknown config key {key!r} for {cls.algo}: ascent calls it {SB3_NAMES[key]} "
                              f"(--set {SB3_NAMES[key]}=...){critic}")
        raise AscentError(f"unknown config key {key!r} for {cls.algo}{suggest(key, types)}")
    kind = types[key]
    numeric = kind in (int, float) or float in typing.get_args(kind)
    if isinstance(value, str) and numeric and value.strip().lower() not in ("none", "null", "inf", "+inf", "-inf", "nan"):
        if not _DECIMAL.fullmatch(value.strip().replace("_", "")):
            raise AscentError(f"bad value for {key}: {value!r} is not a decimal number (e.g. {key}=3e-4)")
    if isinstance(value, str) and kind is not str:
        try:
            value = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            if value.lower() in ("none", "null") and type(None) in typing.get_args(kind):
                return None
            raise AscentError(f"bad value for {key}: {value!r} is not a {_type_name(kind)}") from None
    if kind is float or float in typing.get_args(kind):
        if value is None and type(None) in typing.get_args(kind):
            return None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise AscentError(f"bad value for {key}: {value!r} is not a number")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not (isinstance(value, int) or (isinstance(value, float) and value.is_integer())):
            raise AscentError(f"bad value for {key}: {value!r} is not an integer")
        return int(value)
    if kind is bool:
        if not isinstance(value, bool):
            raise AscentError(f"bad value for {key}: {value!r} is not true or false")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise AscentError(f"bad value for {key}: {value!r} is not a string")
        return value
    if typing.get_origin(kind) is dict:
        if isinstance(value, str):
            try:
                value = tomllib.loads(f"v = {value}")["v"]
            except tomllib.TOMLDecodeError:
                pass
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
            raise AscentError(f"bad value for {key}: {value!r} is not a table like {{ length = 10 }}")
        return _recordable(key, value)
    if typing.get_origin(kind) is list:
        if isinstance(value, int) and not isinstance(value, bool):
            raise AscentError(f"bad value for {key}: {value!r} is not a list; write {key}=[{value}]")
        if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise AscentError(f"bad value for {key}: {value!r} is not a list of integers like [64, 64]")
        return list(value)
    return value


_DECIMAL = re.compile(r"[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?")


def _type_name(kind: Any) -> str:
    return getattr(kind, "__name__", str(kind))


def preset_path(algo: str, env_id: str) -> Path | None:
    """The shipped preset for (algo, env): ALGO-ENV.toml, with '/' as '-' (MinAtar/Breakout-v1:
    MinAtar-Breakout-v1), else the suite's own for a game of one that shares its settings:
    ALGO-atari.toml for an Atari game, ALGO-minatar.toml for a MinAtar one."""
    from ascent.registration import is_atari

    presets = resources.files("ascent") / "presets"
    name = env_id.split(":")[-1].replace("/", "-")
    suite = "atari" if is_atari(env_id) else "minatar" if name.startswith("MinAtar-") else ""
    for candidate in (f"{algo}-{name}.toml", f"{algo}-{suite}.toml" if suite else ""):
        path = presets / candidate
        if candidate and path.is_file():
            return Path(str(path))
    return None


def load_preset(path: str | Path, _chain: tuple[Path, ...] = ()) -> dict[str, Any]:
    """A preset file's fields. ``base = "OTHER.toml"`` (a path beside this file) starts from that
    preset's fields and overrides them with this file's, so a variant states only what it changes."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise AscentError(f"config file {path} not found") from None
    except tomllib.TOMLDecodeError as e:
        raise AscentError(f"config file {path} is not valid TOML: {e}") from None
    data.pop("source", None)
    base = data.pop("base", None)
    if base is None:
        return data
    here = Path(path).resolve()
    if not isinstance(base, str):
        raise AscentError(f"config file {path}: base = {base!r} must be a file name, like base = \"ppo-minatar.toml\"")
    if here in _chain:
        raise AscentError(f"config file {path}: its base chain comes back to itself; remove one of the base lines")
    values = load_preset(here.parent / base, (*_chain, here))
    values.update(data)
    return values


def make_config(
    algo: str,
    env_id: str,
    overrides: dict[str, Any] | None = None,
    preset: str | Path | None = "auto",
) -> Config:
    """Resolve a config: defaults < preset < overrides. Raises AscentError on any bad key or value.
    ``preset``: "auto" (the shipped preset for ALGO-ENV, if any), None or "none", or a TOML path."""
    cls = config_class(algo)
    values: dict[str, Any] = {}
    path = preset_path(algo, env_id) if preset == "auto" else None if preset == "none" else preset
    if path is not None:
        values.update(_read_ortho_init(load_preset(path)))
    values.update(_read_ortho_init(dict(overrides or {})))
    values["env_id"] = env_id
    if cls is ReinforceConfig and "num_envs" in values:
        raise AscentError("reinforce sets num_envs from episodes_per_update; set episodes_per_update instead")
    init = {k: _coerce(cls, k, v) for k, v in values.items() if k != "algo"}
    if values.get("algo", algo) != algo:
        raise AscentError(f"config is for algorithm {values['algo']!r}, not {algo!r}")
    cfg = cls(**init)
    cfg.validate()
    return cfg


def _read_ortho_init(values: dict[str, Any]) -> dict[str, Any]:
    """SB3's ``ortho_init`` (also what runs saved before ``weight_init`` recorded) as ``weight_init``."""
    if "ortho_init" not in values:
        return values
    raw = values.pop("ortho_init")
    flag = {"true": True, "false": False}.get(raw.strip().lower()) if isinstance(raw, str) else raw
    if not isinstance(flag, bool):
        raise AscentError(f"bad value for ortho_init: {raw!r} is not true or false")
    meant = "orthogonal" if flag else "torch"
    if values.setdefault("weight_init", meant) != meant:
        raise AscentError(f"ortho_init={str(flag).lower()} and weight_init={values['weight_init']!r} disagree; "
                          "set weight_init alone")
    return values


def budget_cap() -> int | None:
    """``ASCENT_MAX_STEPS`` as an int, or None when unset."""
    raw = os.environ.get("ASCENT_MAX_STEPS", "").strip()
    if not raw:
        return None
    if not raw.isdigit() or int(raw) < 1:
        raise AscentError(f"ASCENT_MAX_STEPS={raw!r} must be a positive integer")
    return int(raw)


def capped(cfg: Config) -> Config:
    """``cfg`` with its budgets cut to ``ASCENT_MAX_STEPS`` where that is set."""
    cap = budget_cap()
    if cap is None:
        return cfg
    episodes = min(cfg.total_episodes, max(1, cap // 50)) if cfg.total_episodes else 0
    return dataclasses.replace(cfg, total_steps=min(cfg.total_steps, cap), total_episodes=episodes,
                               eval_every=min(cfg.eval_every, cap))


def _target_return(target: float | str | None) -> float | None:
    """``train``'s ``target`` as the config's ``target_return``: "auto" (the env's registered
    threshold: None), None or "none" (train to the budget: inf), or a number."""
    if target == "auto":
        return None
    if target is None or (isinstance(target, str) and target.lower() == "none"):
        return math.inf
    try:
        return float(target)
    except (TypeError, ValueError):
        raise AscentError(f"target={target!r}: give a number, 'none' (train to the budget) or 'auto' "
                          "(the env's registered threshold)") from None


def fresh_config(algo: str, env_id: str, *, config: str | Path | None = None,
                 overrides: dict[str, Any] | None = None, seed: int | None = None, steps: int | None = None,
                 episodes: int | None = None, target: float | str | None = "auto", device: str | None = None,
                 preset: str | Path | None = "auto", factory: bool = False) -> Config:
    """A new run's config from ``train``'s arguments: the config file (or the preset), then the
    overrides, then the explicit arguments, capped by ``ASCENT_MAX_STEPS``. Needs no torch, so the
    CLI checks a command's settings with it before loading the trainer. ``factory``: the env comes
    from a Python factory, not the id."""
    values = dict(load_preset(config)) if config is not None else {}
    values.pop("env_id", None)
    if values.pop("algo", algo) != algo:
        raise AscentError(f"config file {config} is for another algorithm; run it with its own algorithm")
    values.update(overrides or {})
    explicit = {"seed": seed, "total_steps": steps, "total_episodes": episodes, "target_return": _target_return(target),
                "device": device}
    values.update({k: v for k, v in explicit.items() if v is not None})
    if steps is not None and episodes is None and algo == "reinforce":
        values.setdefault("total_episodes", 0)  # --steps alone means a step budget
    cfg = capped(make_config(algo, env_id, values, preset=None if config is not None else preset))
    if (cfg.env_kwargs or factory or cfg.env_workers > 1) and cfg.env_backend == "torch" and "env_backend" not in values:
        # a preset's native env is a faster copy of Gymnasium's, without its parameters or worker
        # processes: use Gymnasium's
        cfg = dataclasses.replace(cfg, env_backend="gymnasium")
    return cfg


def to_dict(cfg: Config) -> dict[str, Any]:
    data = {"algo": cfg.algo, **dataclasses.asdict(cfg)}
    if isinstance(cfg, ReinforceConfig):
        data.pop("num_envs")
    return data


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} as TOML")  # _recordable rules it out first


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _toml_value(k)


def to_toml(cfg: Config, note: str = "") -> str:
    """The resolved config as TOML (None fields are left out and come back as their default);
    ``note`` becomes a comment at the top."""
    lines = [f"# {line}".rstrip() for line in note.splitlines()]
    lines += [f"{k} = {_toml_value(v)}" for k, v in to_dict(cfg).items() if v is not None]
    return "\n".join(lines) + "\n"


def shipped_presets(algo: str) -> list[str]:
    """The envs ascent ships a preset for with ``algo``: ids, and ``atari`` / ``minatar`` for the
    suites' shared presets."""
    names = (p.name for p in (resources.files("ascent") / "presets").iterdir())
    return sorted((n[len(algo) + 1:-len(".toml")].replace("MinAtar-", "MinAtar/") for n in names
                   if n.startswith(f"{algo}-") and n.endswith(".toml")), key=str.lower)


def describe_for_env(algo: str, env_id: str) -> str:
    """``ascent config ALGO ENV``: the config ``ascent train ALGO ENV`` would run, as a config file,
    headed by where its values come from (the preset's own notes included)."""
    cfg = fresh_config(algo, env_id)
    path = preset_path(algo, env_id)
    if path is None:
        envs = [e for e in shipped_presets(algo) if e not in ("atari", "minatar")]
        near = difflib.get_close_matches(env_id, envs, n=1, cutoff=0.8)  # a misspelt id, not any other env
        head = [f"{algo} on {env_id}: no preset ships for this pair, so these are {algo}'s defaults"
                + (f" (a preset ships for {near[0]})." if near else ".")]
        notes: list[str] = []
    else:
        preset = load_preset(path)
        default = dataclasses.asdict(config_class(algo)())
        changed = [k for k in preset if k in default and getattr(cfg, k) != default[k]]
        head = [f"{algo} on {env_id}: the defaults with the shipped preset {path.name}, which sets "
                + ", ".join(changed) + "."]
        notes = [line[1:].strip() for line in path.read_text().splitlines() if line.startswith("#")]
    head.append(f"To change them: save this file, edit it, and run ascent train {algo} {env_id} --config FILE.")
    wrapped = [w for line in head for w in textwrap.wrap(line, 96, break_on_hyphens=False)]
    return to_toml(cfg, "\n".join(wrapped + ([""] + notes if notes else [])))


def describe(algo: str) -> str:
    """A table of every field with its default and meaning, for ``ascent config ALGO``."""
    cls = config_class(algo)
    default = cls()
    base_docs = {f.name: f.metadata.get("doc", "") for f in dataclasses.fields(Config)}
    rows = []
    for f in dataclasses.fields(cls):
        doc = f.metadata.get("doc") or base_docs.get(f.name, "")
        rows.append(f"  {f.name:<22} {_toml_value(getattr(default, f.name)) if getattr(default, f.name) is not None else 'none':<14} {doc}")
    presets = shipped_presets(algo)
    tail = (f"\n\npresets shipped for {algo} (ascent config {algo} ENV prints the config a run on ENV uses): "
            + ", ".join(presets)) if presets else ""
    return f"{algo} config fields (name, default, meaning):\n" + "\n".join(rows) + tail
