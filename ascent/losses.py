"""Policy-gradient losses as pure functions on flat ``[B]`` tensors (to be minimised)."""

from __future__ import annotations

import torch

__all__ = ["policy_gradient_loss", "clipped_surrogate_loss", "value_loss", "approx_kl"]


def policy_gradient_loss(log_probs: torch.Tensor, advantages: torch.Tensor) -> torch.Tensor:
    """-E[log pi(a|s) * A]. The advantage is a fixed weight: detached here, whatever the caller did,
    so this loss can never send a gradient into the critic that produced the baseline."""
    return -(log_probs * advantages.detach()).mean()


def clipped_surrogate_loss(
    log_probs: torch.Tensor, old_log_probs: torch.Tensor, advantages: torch.Tensor, clip: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """PPO's -E[min(r A, clip(r, 1-eps, 1+eps) A)] with r = pi/pi_old; also the ratio."""
    ratio = torch.exp(log_probs - old_log_probs)
    adv = advantages.detach()
    surrogate = torch.min(ratio * adv, ratio.clamp(1.0 - clip, 1.0 + clip) * adv)
    return -surrogate.mean(), ratio


def value_loss(
    values: torch.Tensor, targets: torch.Tensor, old_values: torch.Tensor | None = None, clip: float = 0.0,
) -> torch.Tensor:
    """Mean squared error to the targets; with ``clip > 0`` PPO's pessimistic clipped variant."""
    loss = (values - targets) ** 2
    if clip > 0 and old_values is not None:
        clipped = old_values + (values - old_values).clamp(-clip, clip)
        loss = torch.max(loss, (clipped - targets) ** 2)
    return loss.mean()


def approx_kl(log_ratio: torch.Tensor) -> torch.Tensor:
    """The low-variance estimator E[(r - 1) - log r] of KL(pi_old || pi)."""
    return ((torch.exp(log_ratio) - 1.0) - log_ratio).mean()
