"""ActorCritic: a policy pi(a|s) and an optional value V(s). No knowledge of environments."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import numpy as np
import torch
from torch import nn
from torch.distributions import Distribution

from ascent.accel.layout import mlp_layers
from ascent.distributions import (
    ActionSpec,
    BernoulliHead,
    CategoricalHead,
    GaussianHead,
    MultiCategoricalHead,
    make_head,
    masked_logits,
)
from ascent.kernels import BernoulliSampleKernel, CategoricalSampleKernel, GaussianSampleKernel, MLPForwardKernel, load
from ascent.networks import ImageEncoder, RunningNorm, mlp

__all__ = ["ActorCritic"]


class ActorCritic(nn.Module):
    """Separate actor and critic MLPs over a shared observation normaliser.

    ``dist`` and ``value`` take *normalised* observations (what the rollout stores); ``act``
    takes raw observations and normalises them itself, for evaluation and deployment.

    ``image`` (``{"shape": [...], "layout": "HWC"|"CHW", "scale": 255 or 1}``) marks the flat
    observation as pixels: actor and critic then each start with their own CNN encoder. Separate
    encoders keep the actor's and the critic's parameters (and optimisers) disjoint, so the value
    loss never moves the policy, the property the detached-advantage test checks for the MLPs.
    ``share_encoder=True`` gives them one CNN instead (``self.encoder``, run once per batch), as
    SB3's CnnPolicy and CleanRL's Atari PPO do: half the convolutions, and the value loss then
    shapes the features the policy reads (for the combined losses of PPO and A2C).

    A masked ``action`` (``ActionSpec.masked``) reads the env's action mask from each
    observation's last columns, which the normaliser leaves as they are and actor and critic also
    see as inputs (an image policy's CNN reads the pixels before them): every distribution, sample
    and log-probability here is the policy over the allowed actions (``masked_logits``).
    """

    def __init__(
        self,
        obs_dim: int,
        action: ActionSpec,
        hidden: Sequence[int] = (64, 64),
        activation: str = "tanh",
        critic: bool = True,
        log_std_init: float = 0.0,
        normalize_obs: bool = False,
        image: dict | None = None,
        share_encoder: bool = False,
        weight_init: str = "orthogonal",
        image_encoder: str = "cnn",
        critic_hidden: Sequence[int] | None = None,
    ) -> None:
        super().__init__()
        self._image_encoder = image_encoder
        self._weight_init = weight_init
        if image is not None and normalize_obs:
            raise ValueError("normalize_obs is for vector observations; image pixels are scaled by 1/255")
        if share_encoder and image is None:
            raise ValueError("share_encoder is for image observations (one CNN for actor and critic)")
        if action.masked and (action.kind not in ("discrete", "multi_discrete")
                              or not 0 < action.mask_width <= obs_dim):
            raise ValueError("an action mask is for Discrete and MultiDiscrete actions, as the observation's last "
                             "columns")
        self.obs_dim = obs_dim
        self.action = action
        self.image = image
        self.mask_width = action.mask_width
        self.obs_norm = RunningNorm((obs_dim,), enabled=normalize_obs, passthrough=self.mask_width)
        # one CNN ahead of both MLPs, or None (each network then holds its own encoder, if any)
        self.encoder = self._encoder() if share_encoder else None
        self.actor = self._net(hidden, action.param_dim, activation, 0.01)
        self.head = make_head(action, log_std_init)
        # (SB3's net_arch=dict(pi=..., vf=...): the critic's own widths where given)
        self.critic = self._net(hidden if critic_hidden is None else critic_hidden, 1, activation, 1.0) if critic else None
        # the compiled actor sample and critic forward (ascent.kernels); False: none can be had,
        # None: not looked up yet
        self._sampler: CategoricalSampleKernel | GaussianSampleKernel | BernoulliSampleKernel | bool | None = None
        self._valuer: MLPForwardKernel | bool | None = None

    def _encoder(self) -> ImageEncoder:
        assert self.image is not None
        return ImageEncoder(self.image["shape"], self.image["layout"], self.image.get("scale", 255.0),
                            self._image_encoder, self.image.get("extra", 0), self.image.get("more", ()))

    def _net(self, hidden: Sequence[int], out_dim: int, activation: str, out_gain: float) -> nn.Sequential:
        if self.encoder is not None:
            return mlp(self.encoder.features, hidden, out_dim, activation, out_gain, self._weight_init)
        if self.image is None:
            return mlp(self.obs_dim, hidden, out_dim, activation, out_gain, self._weight_init)
        encoder = self._encoder()
        return nn.Sequential(encoder, *mlp(encoder.features, hidden, out_dim, activation, out_gain, self._weight_init))

    def features(self, obs: torch.Tensor) -> torch.Tensor:
        """What actor and critic read: the shared encoder's features, or the observations (an
        image's pixels alone, where an action mask follows them)."""
        if self.image is not None and self.mask_width:
            obs = obs[..., :-self.mask_width]
        return obs if self.encoder is None else self.encoder(obs)

    def actor_output(self, obs: torch.Tensor) -> torch.Tensor:
        """The actor network's output (logits, or the Gaussian's mean) for normalised observations,
        a masked action's logit replaced (``masked_logits``)."""
        return self._masked(_forward(self.actor, self.features(obs)), obs)

    def _masked(self, logits: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        return logits if not self.mask_width else masked_logits(logits, obs[..., -self.mask_width:])

    def __getstate__(self) -> dict:
        # the compiled forward passes hold raw pointers: a copy builds its own
        state = self.__dict__.copy()
        state["_sampler"] = None
        state["_valuer"] = None
        return state

    @property
    def has_critic(self) -> bool:
        return self.critic is not None

    def dist(self, obs: torch.Tensor) -> Distribution:
        """pi(.|s) for normalised observations ``[B, obs_dim]``."""
        return self.head(self.actor_output(obs))

    def sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(action, log pi(action|s)) for normalised observations: the collector's fast path,
        equal in law to ``dist(obs).sample()`` and its ``log_prob``."""
        sampler = self._sampler if self._sampler is not None else self._sample_kernel()
        if sampler and _kernel_input(obs):
            drawn = sampler(obs)  # type: ignore[operator]
            if drawn is not None:  # None: the parameters were moved off float32 CPU storage
                return drawn
        return self.head.sample(self.actor_output(obs))

    def sample_and_value(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(action, log pi(action|s), V(s)) from one pass of a shared encoder: the collector's path
        where actor and critic share one (an image policy's CNN), so the critic need not encode the
        rollout's frames a second time. The action and its log-probability are ``sample``'s, drawn
        with the same random numbers; V(s) is ``value(obs)`` up to float rounding."""
        assert self.encoder is not None and self.critic is not None
        x = self.features(obs)
        action, log_prob = self.head.sample(self._masked(_forward(self.actor, x), obs))
        return action, log_prob, _forward(self.critic, x).squeeze(-1)

    @property
    def shares_encoder(self) -> bool:
        """Whether actor and critic read one encoder's features (``sample_and_value`` applies)."""
        return self.encoder is not None and self.critic is not None

    def rollout_sampler(self, obs: np.ndarray, actions: np.ndarray, log_probs: np.ndarray
                        ) -> Callable[[int], None] | None:
        """``sample(t)`` that writes ``sample(obs[t])`` into ``actions[t]`` and ``log_probs[t]`` of
        time-major NumPy buffers (``actions`` int64 [T, N] for a Categorical, [T, N, parts] for a
        MultiDiscrete, float32 [T, N, A] for a Gaussian), drawing what T calls of ``sample`` would: the collector's path for NumPy envs
        (``over_rows`` of the compiled sampler), or None where the compiled sampler does not apply
        (then the collector calls ``sample``)."""
        sampler = self._sample_kernel()
        if sampler is None or torch.is_grad_enabled():
            return None
        return sampler.over_rows(obs, actions, log_probs)

    def _sample_kernel(self) -> CategoricalSampleKernel | GaussianSampleKernel | BernoulliSampleKernel | None:
        """The compiled sampler (``ascent.kernels``) for a Categorical, MultiDiscrete or Gaussian MLP actor, or
        None."""
        if self._sampler is None:
            if self.encoder is not None:  # the kernels read the observations with the actor's MLP alone
                self._sampler = False
            elif isinstance(self.head, CategoricalHead):
                self._sampler = _compiled(self.actor, CategoricalSampleKernel, bool(self.mask_width))
            elif isinstance(self.head, MultiCategoricalHead):
                self._sampler = _compiled(self.actor, CategoricalSampleKernel, bool(self.mask_width), self.head.nvec)
            elif isinstance(self.head, GaussianHead):
                self._sampler = _compiled(self.actor, GaussianSampleKernel, self.head.log_std)
            elif isinstance(self.head, BernoulliHead):
                self._sampler = _compiled(self.actor, BernoulliSampleKernel)
            else:
                self._sampler = False
        samplers = (CategoricalSampleKernel, GaussianSampleKernel, BernoulliSampleKernel)
        return self._sampler if isinstance(self._sampler, samplers) else None

    def _value_kernel(self) -> MLPForwardKernel | None:
        """The compiled critic forward (``ascent.kernels``) for an MLP critic, or None."""
        if self._valuer is None:
            self._valuer = self.critic is not None and self.encoder is None and _compiled(self.critic, MLPForwardKernel)
        return self._valuer if isinstance(self._valuer, MLPForwardKernel) else None

    def evaluate_actions(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """(log pi(a|s), entropy of pi(.|s), V(s) or None) for normalised observations: what the
        losses need, by the hook-free forward and closed-form heads (the update's fast path;
        equal to ``dist(obs).log_prob(actions)``, ``dist(obs).entropy()`` and ``value(obs)``)."""
        x = self.features(obs)  # once for both networks where they share an encoder
        log_prob, entropy = self.head.log_prob_entropy(self._masked(_forward(self.actor, x), obs), actions)
        value = None if self.critic is None else _forward(self.critic, x).squeeze(-1)
        return log_prob, entropy, value

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """V(s) ``[B]`` for normalised observations."""
        if self.critic is None:
            raise RuntimeError("this policy has no critic (baseline='none')")
        valuer = self._valuer if self._valuer is not None else self._value_kernel()
        if valuer and _kernel_input(obs):
            values = valuer(obs)  # type: ignore[operator]
            if values is not None:
                return values.squeeze(-1)
        return _forward(self.critic, self.features(obs)).squeeze(-1)

    def actor_parameters(self) -> list[nn.Parameter]:
        shared = [] if self.encoder is None else list(self.encoder.parameters())
        return [*shared, *self.actor.parameters(), *self.head.parameters()]

    def critic_parameters(self) -> list[nn.Parameter]:
        shared = [] if self.encoder is None else list(self.encoder.parameters())
        return [] if self.critic is None else [*shared, *self.critic.parameters()]

    @torch.no_grad()
    def act(self, obs: torch.Tensor, deterministic: bool = False) -> torch.Tensor:
        """Actions for raw observations ``[B, obs_dim]``: the mode, or a sample."""
        dist = self.dist(self.obs_norm.normalize(obs))
        return dist.mode if deterministic else dist.sample()


_K = TypeVar("_K", CategoricalSampleKernel, GaussianSampleKernel, BernoulliSampleKernel, MLPForwardKernel)


def _compiled(net: nn.Sequential, kernel: type[_K], *extra: Any) -> _K | bool:
    """``kernel`` over ``net``'s Linear layers (and ``extra``: a log-std, a masked flag), or False
    where it cannot be had: not an ``mlp()``, no compiled library, or parameters that are not
    float32 on the CPU."""
    split = mlp_layers(net)
    if split is None or load() is None:
        return False
    try:
        return kernel(*split, *extra)
    except ValueError:
        return False


def _kernel_input(obs: torch.Tensor) -> bool:
    """Whether the compiled forward passes may take ``obs``: a float32 CPU batch outside autograd
    (they compute no gradient), of at least one row."""
    return (obs.dtype is torch.float32 and not obs.is_cuda and obs.dim() == 2 and obs.shape[0] > 0
            and not torch.is_grad_enabled())


def _forward(net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``net(x)`` for an ``mlp()`` without nn.Module's per-call hooks: the collector calls it
    once per step, where that overhead is a large share of a small network's cost."""
    for layer in net:
        if isinstance(layer, nn.Linear):
            x = torch.nn.functional.linear(x, layer.weight, layer.bias)
        elif isinstance(layer, nn.Tanh):
            x = torch.tanh(x)
        elif isinstance(layer, nn.ReLU):
            x = torch.relu(x)
        else:
            x = layer(x)
    return x
