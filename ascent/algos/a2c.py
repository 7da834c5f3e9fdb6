"""A2C (Mnih et al., 2016, synchronous): one step on pg + vf_coef * value - ent_coef * entropy.

Advantages are GAE(lambda) over short n-step rollouts from many envs; lambda = 1 gives the
n-step return minus V(s), bootstrapped from the critic at the rollout's end and at time limits.
"""

from __future__ import annotations

from typing import Any

import torch

from ascent.accel import Gradient, parameter_order, read_metrics
from ascent.algos.common import Batch, adam, clip_and_step, explained_variance, gae_batch, normalize, rmsprop
from ascent.config import A2CConfig
from ascent.losses import policy_gradient_loss, value_loss
from ascent.policy import ActorCritic
from ascent.rollout import Rollout, add_values

Config = A2CConfig


def loss(policy: ActorCritic, batch: Batch, cfg: A2CConfig, progress: float = 0.0
         ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L = -E[log pi(a|s) A] + vf_coef * E[(V(s) - G)^2] - ent_coef * E[H], A standardised over the
    batch if configured; the metrics are detached."""
    advantages = normalize(batch.advantages) if cfg.normalize_advantages else batch.advantages
    log_probs, entropy, values = policy.evaluate_actions(batch.obs, batch.actions)
    assert values is not None, "A2C needs a critic"
    policy_loss = policy_gradient_loss(log_probs, advantages)
    value = value_loss(values, batch.returns)
    total = policy_loss + cfg.vf_coef * value - cfg.ent_coef * entropy.mean()
    with torch.no_grad():
        metrics = {"loss/policy": policy_loss.detach(), "loss/value": value.detach(), "policy/entropy": entropy.mean()}
    return total, metrics


def make_optimizers(policy: ActorCritic, cfg: A2CConfig) -> dict[str, torch.optim.Optimizer]:
    if cfg.optimizer == "rmsprop":
        return {"all": rmsprop(parameter_order(policy), lr=cfg.lr, alpha=0.99, eps=1e-5)}
    return {"all": adam(parameter_order(policy), lr=cfg.lr, eps=1e-5)}


def estimate(rollout: Rollout, cfg: A2CConfig) -> Batch:
    # advantages are standardised (if configured) in loss(), over the one batch
    return gae_batch(rollout, cfg.gamma, cfg.gae_lambda, normalize_advantages=False)


def update_from_rollout(
    policy: ActorCritic, optimizers: dict[str, torch.optim.Optimizer], rollout: Rollout, cfg: A2CConfig,
    progress: float, gradient: Gradient | None = None,
) -> dict[str, float]:
    """``estimate`` then one step on ``loss``; an accelerator may do both in one call."""
    gradient = gradient or Gradient(loss, policy, cfg)

    def reference() -> tuple[dict[str, Any], float]:
        batch = estimate(add_values(policy, rollout), cfg)
        return gradient.autograd(batch, progress), explained_variance(batch.values, batch.returns)

    opt = optimizers["all"]
    opt.zero_grad(set_to_none=True)
    metrics, explained = gradient.from_rollout(rollout, progress, reference)
    return _step(opt, cfg, metrics, explained, progress)


def update(
    policy: ActorCritic, optimizers: dict[str, torch.optim.Optimizer], batch: Batch, cfg: A2CConfig, progress: float,
    gradient: Gradient | None = None,
) -> dict[str, float]:
    """One step on ``loss`` over an estimated batch."""
    gradient = gradient or Gradient(loss, policy, cfg)
    opt = optimizers["all"]
    opt.zero_grad(set_to_none=True)
    return _step(opt, cfg, gradient(batch, progress), explained_variance(batch.values, batch.returns), progress)


def _step(opt: torch.optim.Optimizer, cfg: A2CConfig, metrics: dict[str, Any], explained: float, progress: float
          ) -> dict[str, float]:
    lr = cfg.lr_at(progress)
    for group in opt.param_groups:
        group["lr"] = lr
    grad_norm = float(clip_and_step(opt, cfg.max_grad_norm))
    out = read_metrics(metrics)  # one read
    out["value/explained_variance"] = explained
    out["grad/norm"] = grad_norm
    out["train/lr"] = lr
    return out
