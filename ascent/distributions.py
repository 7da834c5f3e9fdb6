"""Action-space description and the factory that maps it to a distribution head.

The dispatch on the kind of action space happens once, here; the policy then calls the head
without knowing which kind it has. Heads return plain ``torch.distributions`` objects whose
``log_prob`` and ``entropy`` are already summed over action dimensions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn
from torch.distributions import Categorical, Distribution, Independent, Normal

__all__ = ["ActionSpec", "make_head", "CategoricalHead", "GaussianHead", "categorical", "diagonal_gaussian",
           "sample_categorical", "sample_gaussian"]


@dataclass(frozen=True)
class ActionSpec:
    """What the policy needs to know about an action space, free of any env library.

    kind: ``"discrete"`` (``n`` choices) or ``"box"`` (a vector of ``shape``, bounds low/high).
    """

    kind: str
    n: int = 0
    shape: tuple[int, ...] = ()
    low: list[float] = field(default_factory=list)
    high: list[float] = field(default_factory=list)

    @property
    def param_dim(self) -> int:
        """Width of the actor network's output."""
        return self.n if self.kind == "discrete" else int(torch.tensor(self.shape).prod())

    def to_dict(self) -> dict:
        return {"kind": self.kind, "n": self.n, "shape": list(self.shape), "low": self.low, "high": self.high}

    @classmethod
    def from_dict(cls, d: dict) -> ActionSpec:
        return cls(d["kind"], int(d["n"]), tuple(d["shape"]), list(d["low"]), list(d["high"]))


def categorical(logits: torch.Tensor) -> Distribution:
    return Categorical(logits=logits, validate_args=False)


def diagonal_gaussian(mean: torch.Tensor, log_std: torch.Tensor) -> Distribution:
    """N(mean, exp(log_std)^2) per dimension; log-prob and entropy summed over the last one."""
    std = log_std.exp().expand_as(mean)
    return Independent(Normal(mean, std, validate_args=False), 1, validate_args=False)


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


class CategoricalHead(nn.Module):
    """Actor outputs are the logits of a Categorical."""

    def forward(self, logits: torch.Tensor) -> Distribution:
        return categorical(logits)

    def sample(self, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return sample_categorical(logits)


class GaussianHead(nn.Module):
    """Diagonal Gaussian N(mu(s), sigma^2) with a state-independent learned log-std."""

    def __init__(self, dim: int, log_std_init: float) -> None:
        super().__init__()
        self.log_std = nn.Parameter(torch.full((dim,), float(log_std_init)))

    def forward(self, mean: torch.Tensor) -> Distribution:
        return diagonal_gaussian(mean, self.log_std)

    def sample(self, mean: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return sample_gaussian(mean, self.log_std)


def make_head(spec: ActionSpec, log_std_init: float = 0.0) -> nn.Module:
    if spec.kind == "discrete":
        return CategoricalHead()
    if spec.kind == "box":
        return GaussianHead(spec.param_dim, log_std_init)
    raise ValueError(f"no distribution head for action kind {spec.kind!r}")
