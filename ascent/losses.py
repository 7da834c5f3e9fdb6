"""Policy-gradient losses as pure functions on flat ``[B]`` tensors (to be minimised).

``dim`` (default: all) is the axis the expectation averages over; batched multi-seed training
passes ``dim=1`` on ``[K, B]`` tensors and gets one loss per seed.
"""

from __future__ import annotations

import torch

__all__ = ["policy_gradient_loss", "clipped_surrogate_loss", "value_loss", "approx_kl"]


def _mean(x: torch.Tensor, dim: int | None) -> torch.Tensor:
    return x.mean() if dim is None else x.mean(dim)


def policy_gradient_loss(log_probs: torch.Tensor, advantages: torch.Tensor, dim: int | None = None) -> torch.Tensor:
    """-E[log pi(a|s) * A]. The advantage is a fixed weight: detached here, whatever the caller did,
    so this loss can never send a gradient into the critic that produced the baseline."""
    return -_mean(log_probs * advantages.detach(), dim)


def clipped_surrogate_loss(
    log_probs: torch.Tensor, old_log_probs: torch.Tensor, advantages: torch.Tensor, clip: float,
    dim: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """PPO's -E[min(r A, clip(r, 1-eps, 1+eps) A)] with r = pi/pi_old; also the ratio."""
    ratio = torch.exp(log_probs - old_log_probs)
    adv = advantages.detach()
    surrogate = torch.min(ratio * adv, ratio.clamp(1.0 - clip, 1.0 + clip) * adv)
    return -_mean(surrogate, dim), ratio


def value_loss(
    values: torch.Tensor, targets: torch.Tensor, old_values: torch.Tensor | None = None, clip: float = 0.0,
    dim: int | None = None,
) -> torch.Tensor:
    """Mean squared error to the targets; with ``clip > 0`` PPO's pessimistic clipped variant."""
    loss = (values - targets) ** 2
    if clip > 0 and old_values is not None:
        clipped = old_values + (values - old_values).clamp(-clip, clip)
        loss = torch.max(loss, (clipped - targets) ** 2)
    return _mean(loss, dim)


def approx_kl(log_ratio: torch.Tensor, dim: int | None = None) -> torch.Tensor:
    """The low-variance estimator E[(r - 1) - log r] of KL(pi_old || pi)."""
    return _mean((torch.exp(log_ratio) - 1.0) - log_ratio, dim)
