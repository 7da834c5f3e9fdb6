"""Policy-gradient losses as pure functions on flat ``[B]`` tensors (to be minimised).

``dim`` (default: all) is the axis the expectation averages over; batched multi-seed training
passes ``dim=1`` on ``[K, B]`` tensors and gets one loss per seed.
"""

from __future__ import annotations

import torch

__all__ = ["policy_gradient_loss", "clipped_surrogate_loss", "value_loss", "approx_kl",
           "policy_gradient_loss_grad", "clipped_surrogate_loss_grad", "value_loss_grad", "entropy_bonus_grad"]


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


# The same two losses with their gradients in closed form. PPO's update takes these instead of
# autograd through the loss: on a CPU each autograd node costs microseconds of bookkeeping, and the
# loss has more nodes than the networks. Tests hold them equal to autograd of the definitions above.


def policy_gradient_loss_grad(log_probs: torch.Tensor, advantages: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``policy_gradient_loss`` (flat ``[B]``) and d loss / d log_probs = -A / B."""
    adv = advantages.detach()
    return -(log_probs * adv).mean(), adv * (-1.0 / adv.numel())


def clipped_surrogate_loss_grad(
    log_probs: torch.Tensor, old_log_probs: torch.Tensor, advantages: torch.Tensor, clip: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``clipped_surrogate_loss`` (flat ``[B]``), the ratio, and d loss / d log_probs.

    With r = exp(log pi - log pi_old), d(r A)/d log pi = r A. The minimum passes that gradient on
    where it takes the unclipped term, and where the clipped one with r inside [1 - eps, 1 + eps]
    (there the two terms are equal); where it takes the clipped term with r outside, the gradient is
    zero: that sample has already moved the policy as far as PPO allows.
    """
    adv = advantages.detach()
    ratio = torch.exp(log_probs - old_log_probs)
    clipped_ratio = ratio.clamp(1.0 - clip, 1.0 + clip)
    unclipped, clipped = ratio * adv, clipped_ratio * adv
    live = (unclipped <= clipped) | (clipped_ratio == ratio)
    grad = torch.where(live, unclipped, 0.0) * (-1.0 / ratio.numel())
    return -torch.minimum(unclipped, clipped).mean(), ratio, grad


def value_loss_grad(
    values: torch.Tensor, targets: torch.Tensor, old_values: torch.Tensor | None = None, clip: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``value_loss`` (flat ``[B]``) and d loss / d values."""
    err = values - targets
    scale = 2.0 / values.numel()
    if clip > 0 and old_values is not None:
        delta = values - old_values
        err_clipped = old_values + delta.clamp(-clip, clip) - targets
        sq, sq_clipped = err.square(), err_clipped.square()
        g_clipped = torch.where(delta.abs() <= clip, err_clipped, 0.0)
        # the max passes the gradient of the larger term; a tie splits it evenly, as torch.max does
        grad = torch.where(sq > sq_clipped, err, torch.where(sq < sq_clipped, g_clipped, 0.5 * (err + g_clipped)))
        return torch.maximum(sq, sq_clipped).mean(), grad * scale
    return err.square().mean(), err * scale


def entropy_bonus_grad(entropy: torch.Tensor, coef: float) -> torch.Tensor | None:
    """d(-coef * mean(entropy)) / d entropy for a flat ``[B]`` entropy; None when ``coef`` is 0 (no
    such term, so ``ActorCritic.evaluate_actions_vjp``'s backward skips it)."""
    return torch.full_like(entropy, -coef / entropy.numel()) if coef else None

