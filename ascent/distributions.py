"""Action-space description and the factory that maps it to a distribution head.

The dispatch on the kind of action space happens once, here; the policy then calls the head
without knowing which kind it has. Heads return plain ``torch.distributions`` objects whose
``log_prob`` and ``entropy`` are already summed over action dimensions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.distributions import Bernoulli, Categorical, Distribution, Independent, Normal, kl_divergence, register_kl

__all__ = ["ActionSpec", "make_head", "masked_logits", "MASKED_LOGIT", "CategoricalHead", "GaussianHead",
           "MultiCategoricalHead", "BernoulliHead", "MultiCategorical", "categorical", "diagonal_gaussian", "multi_categorical", "independent_bernoulli",
           "sample_categorical", "sample_gaussian", "sample_multi_categorical", "sample_bernoulli",
           "categorical_log_prob_entropy", "gaussian_log_prob_entropy"]


@dataclass(frozen=True)
class ActionSpec:
    """What the policy needs to know about an action space, free of any env library.

    kind: ``"discrete"`` (``n`` choices), ``"box"`` (a float vector of ``shape``, bounds low/high),
    ``"multi_discrete"`` (one choice from each of ``nvec``) or ``"multi_binary"`` (``n`` bits).
    ``start``: a Discrete's first value, or a MultiDiscrete's per component (Gymnasium's
    ``start``); empty when every one is 0. The policy samples choices from 0, as indices into its
    logits, and ``to_env`` adds ``start`` where an action leaves for the env.
    ``masked``: the observation's last ``param_dim`` columns are the env's action mask, 1 where
    an action is allowed (``ascent.envs.masks``); a masked action has probability 0.
    """

    kind: str
    n: int = 0
    shape: tuple[int, ...] = ()
    low: list[float] = field(default_factory=list)
    high: list[float] = field(default_factory=list)
    nvec: tuple[int, ...] = ()
    start: tuple[int, ...] = ()
    masked: bool = False

    @property
    def offset(self) -> int | tuple[int, ...]:
        """What ``to_env`` adds: a Discrete's one ``start``, a MultiDiscrete's one per component."""
        return self.start[0] if self.kind == "discrete" and self.start else self.start

    def to_env(self, choices: np.ndarray) -> np.ndarray:
        """The env's actions for the policy's choices (one action, or one per row)."""
        return choices + np.asarray(self.offset, dtype=choices.dtype) if self.start else choices

    @property
    def param_dim(self) -> int:
        """Width of the actor network's output."""
        if self.kind in ("discrete", "multi_binary"):
            return self.n
        if self.kind == "multi_discrete":
            return sum(self.nvec)
        return math.prod(self.shape)

    def to_dict(self) -> dict:
        return {"kind": self.kind, "n": self.n, "shape": list(self.shape), "low": self.low, "high": self.high,
                "nvec": list(self.nvec), "start": list(self.start), "masked": self.masked}

    @classmethod
    def from_dict(cls, d: dict) -> ActionSpec:
        return cls(d["kind"], int(d["n"]), tuple(d["shape"]), list(d["low"]), list(d["high"]),
                   tuple(int(k) for k in d.get("nvec", ())), tuple(int(k) for k in d.get("start", ())),
                   bool(d.get("masked", False)))

    @property
    def mask_width(self) -> int:
        """Columns of the observation that are the action mask (0: unmasked)."""
        return self.param_dim if self.masked else 0


# A masked action's logit. Finite, not -inf: a masked action's share of the entropy, p log p, is
# then 0 * (-1e8) = 0 where -inf would give 0 * -inf = nan, and its probability still rounds to
# exactly 0 (exp(-1e8) underflows in float32 and float64 alike).
MASKED_LOGIT = -1e8


def masked_logits(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The logits where ``mask`` allows an action (> 0.5), ``MASKED_LOGIT`` where it does not: the
    softmax is then the policy renormalised over the allowed actions, and no gradient reaches a
    masked action's logit."""
    return torch.where(mask > 0.5, logits, MASKED_LOGIT)


def categorical(logits: torch.Tensor) -> Distribution:
    return Categorical(logits=logits, validate_args=False)


def diagonal_gaussian(mean: torch.Tensor, log_std: torch.Tensor) -> Distribution:
    """N(mean, exp(log_std)^2) per dimension; log-prob and entropy summed over the last one."""
    std = log_std.exp().expand_as(mean)
    return Independent(Normal(mean, std, validate_args=False), 1, validate_args=False)


class MultiCategorical(Distribution):
    """Independent Categoricals, one per action component (a factorised MultiDiscrete policy):
    log-prob and entropy are the sums over components, actions are ``[..., len(nvec)]``."""

    arg_constraints: dict = {}

    def __init__(self, logits: torch.Tensor, nvec: tuple[int, ...]) -> None:
        self.parts = [Categorical(logits=x, validate_args=False) for x in torch.split(logits, list(nvec), -1)]
        super().__init__(batch_shape=logits.shape[:-1], event_shape=torch.Size((len(nvec),)), validate_args=False)

    def sample(self, sample_shape: torch.Size | list[int] | tuple[int, ...] = torch.Size()) -> torch.Tensor:
        return torch.stack([p.sample(sample_shape) for p in self.parts], -1)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        return torch.stack([p.log_prob(v) for p, v in zip(self.parts, value.long().unbind(-1))], -1).sum(-1)

    def entropy(self) -> torch.Tensor:
        return torch.stack([p.entropy() for p in self.parts], -1).sum(-1)

    @property
    def mode(self) -> torch.Tensor:
        return torch.stack([p.logits.argmax(-1) for p in self.parts], -1)


@register_kl(MultiCategorical, MultiCategorical)
def _kl_multi_categorical(p: MultiCategorical, q: MultiCategorical) -> torch.Tensor:
    """KL of independent components: the sum of theirs (TRPO's trust region over a MultiDiscrete policy)."""
    return torch.stack([kl_divergence(a, b) for a, b in zip(p.parts, q.parts)], -1).sum(-1)


def multi_categorical(logits: torch.Tensor, nvec: tuple[int, ...]) -> Distribution:
    return MultiCategorical(logits, nvec)


def independent_bernoulli(logits: torch.Tensor) -> Distribution:
    """One Bernoulli per bit (MultiBinary); log-prob and entropy summed over bits."""
    return Independent(Bernoulli(logits=logits, validate_args=False), 1, validate_args=False)


def sample_categorical(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(action, log-prob) by the Gumbel-max trick: the same law as ``Categorical.sample``,
    in a few elementwise ops instead of a normalising pass and ``torch.multinomial``."""
    log_p = torch.log_softmax(logits, -1)
    u = torch.rand_like(log_p).clamp_(min=torch.finfo(log_p.dtype).tiny)
    action = torch.argmax(log_p - torch.log(-torch.log(u)), -1)
    return action, log_p.gather(-1, action.unsqueeze(-1)).squeeze(-1)


def sample_gaussian(mean: torch.Tensor, log_std: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(action, log-prob summed over dimensions), the closed form of ``diagonal_gaussian``."""
    noise = torch.randn_like(mean)
    action = mean + log_std.exp() * noise
    log_prob = -0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    return action, log_prob.sum(-1)


def sample_multi_categorical(logits: torch.Tensor, nvec: tuple[int, ...]) -> tuple[torch.Tensor, torch.Tensor]:
    """(action ``[..., len(nvec)]``, log-prob summed over components), one Gumbel-max per component."""
    parts = [sample_categorical(x) for x in torch.split(logits, list(nvec), -1)]
    return torch.stack([a for a, _ in parts], -1), torch.stack([lp for _, lp in parts], -1).sum(-1)


def sample_bernoulli(logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(bits as float 0/1, log-prob summed over bits): bit = [u < sigmoid(logit)]."""
    bits = (torch.rand_like(logits) < torch.sigmoid(logits)).to(logits.dtype)
    # log p(bit) = bit*log(sigmoid(l)) + (1 - bit)*log(sigmoid(-l)) = -softplus(-l) - (1 - bit)*l
    log_prob = -torch.nn.functional.softplus(-logits) - (1.0 - bits) * logits
    return bits, log_prob.sum(-1)


def categorical_log_prob_entropy(logits: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """log pi(a|s) and H[pi(.|s)] of ``categorical(logits)`` from one log-softmax (differentiable)."""
    log_p = torch.log_softmax(logits, -1)
    log_prob = log_p.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
    entropy = -(log_p.exp() * log_p).sum(-1)
    return log_prob, entropy


def gaussian_log_prob_entropy(mean: torch.Tensor, log_std: torch.Tensor,
                              actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The closed forms of ``diagonal_gaussian(mean, log_std)``'s log-prob and entropy, summed over
    the last dimension (``log_std`` broadcasts against ``mean``; differentiable)."""
    z = (actions - mean) * torch.exp(-log_std)
    log_prob = (-0.5 * z.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
    entropy = (0.5 + 0.5 * math.log(2 * math.pi) + log_std).sum(-1).expand_as(log_prob)
    return log_prob, entropy


class CategoricalHead(nn.Module):
    """Actor outputs are the logits of a Categorical."""

    def forward(self, logits: torch.Tensor) -> Distribution:
        return categorical(logits)

    def log_prob_entropy(self, logits: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return categorical_log_prob_entropy(logits, actions)

    def sample(self, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return sample_categorical(logits)


class GaussianHead(nn.Module):
    """Diagonal Gaussian N(mu(s), sigma^2) with a state-independent learned log-std."""

    def __init__(self, dim: int, log_std_init: float) -> None:
        super().__init__()
        self.log_std = nn.Parameter(torch.full((dim,), float(log_std_init)))

    def forward(self, mean: torch.Tensor) -> Distribution:
        return diagonal_gaussian(mean, self.log_std)

    def log_prob_entropy(self, mean: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return gaussian_log_prob_entropy(mean, self.log_std, actions)

    def sample(self, mean: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return sample_gaussian(mean, self.log_std)


class _DistributionHead(nn.Module):
    """A head whose log-prob and entropy come from its distribution object (no closed form)."""

    def log_prob_entropy(self, params: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        dist = self(params)
        return dist.log_prob(actions), dist.entropy()


class MultiCategoricalHead(_DistributionHead):
    """Actor outputs are the concatenated logits of one Categorical per MultiDiscrete component."""

    def __init__(self, nvec: tuple[int, ...]) -> None:
        super().__init__()
        self.nvec = tuple(nvec)

    def forward(self, logits: torch.Tensor) -> Distribution:
        return multi_categorical(logits, self.nvec)

    def sample(self, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return sample_multi_categorical(logits, self.nvec)


class BernoulliHead(_DistributionHead):
    """Actor outputs are one logit per MultiBinary bit."""

    def forward(self, logits: torch.Tensor) -> Distribution:
        return independent_bernoulli(logits)

    def sample(self, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return sample_bernoulli(logits)


def make_head(spec: ActionSpec, log_std_init: float = 0.0) -> Any:
    if spec.kind == "discrete":
        return CategoricalHead()
    if spec.kind == "multi_discrete":
        return MultiCategoricalHead(spec.nvec)
    if spec.kind == "multi_binary":
        return BernoulliHead()
    if spec.kind == "box":
        return GaussianHead(spec.param_dim, log_std_init)
    raise ValueError(f"no distribution head for action kind {spec.kind!r}")
