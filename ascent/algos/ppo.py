"""PPO (Schulman et al., 2017): several epochs of minibatch steps on the clipped surrogate.

The ratio r = pi(a|s) / pi_old(a|s) is clipped to [1 - eps, 1 + eps] where it would move the
objective further in the advantage's direction, so no update strays far from the old policy.
"""

from __future__ import annotations

import torch

from ascent.accel import Gradient, parameter_order, read_metrics
from ascent.algos.common import Batch, adam, clip_and_step, explained_variance, gae_batch, minibatches, normalize
from ascent.config import PPOConfig
from ascent.losses import approx_kl, clipped_surrogate_loss, value_loss
from ascent.policy import ActorCritic
from ascent.rollout import Rollout

Config = PPOConfig


def loss(policy: ActorCritic, mb: Batch, cfg: PPOConfig, progress: float = 0.0
         ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L = -E[min(r A, clip(r, 1 - eps, 1 + eps) A)] + vf_coef * E[(V - G)^2] - ent_coef * E[H],
    the advantages A standardised over the minibatch; the metrics are detached."""
    clip = cfg.clip_at(progress)
    advantages = normalize(mb.advantages) if cfg.normalize_advantages else mb.advantages
    log_probs, entropy, values = policy.evaluate_actions(mb.obs, mb.actions)
    assert values is not None, "PPO needs a critic"
    policy_loss, ratio = clipped_surrogate_loss(log_probs, mb.log_probs, advantages, clip)
    value = value_loss(values, mb.returns, mb.values, cfg.clip_range_vf)
    total = policy_loss + cfg.vf_coef * value - cfg.ent_coef * entropy.mean()
    with torch.no_grad():
        metrics = {
            "loss/policy": policy_loss.detach(),
            "loss/value": value.detach(),
            "policy/entropy": entropy.mean(),
            "policy/approx_kl": approx_kl(log_probs - mb.log_probs),
            "policy/clip_fraction": ((ratio - 1.0).abs() > clip).float().mean(),
        }
    return total, metrics


def make_optimizers(policy: ActorCritic, cfg: PPOConfig) -> dict[str, torch.optim.Optimizer]:
    return {"all": adam(parameter_order(policy), lr=cfg.lr, eps=1e-5)}


def estimate(rollout: Rollout, cfg: PPOConfig) -> Batch:
    # PPO standardises per minibatch, in loss(), not over the whole batch.
    return gae_batch(rollout, cfg.gamma, cfg.gae_lambda, normalize_advantages=False)


def update(
    policy: ActorCritic, optimizers: dict[str, torch.optim.Optimizer], batch: Batch, cfg: PPOConfig, progress: float,
    gradient: Gradient | None = None,
) -> dict[str, float]:
    """``cfg.epochs`` passes of minibatch steps on ``loss``; stops early past 1.5 * target_kl."""
    gradient = gradient or Gradient(loss, policy, cfg)
    opt = optimizers["all"]
    lr = cfg.lr_at(progress)
    for group in opt.param_groups:
        group["lr"] = lr
    # metrics accumulate as tensors, read once at the end: a .item() per minibatch is a
    # synchronisation on CUDA and a Python round trip everywhere
    sums: dict[str, torch.Tensor | float] = {}
    grad_sum = 0.0
    steps, stopped = 0, False
    whole = cfg.minibatch_size >= len(batch)  # one minibatch: the whole batch, no shuffled copy
    for _ in range(cfg.epochs):
        for mb in [batch] if whole else minibatches(batch, cfg.minibatch_size):
            opt.zero_grad(set_to_none=True)
            metrics = gradient(mb, progress)
            if cfg.target_kl > 0 and float(metrics["policy/approx_kl"]) > 1.5 * cfg.target_kl:
                stopped = True  # this minibatch already strays too far: stop before stepping
                break
            grad_sum += clip_and_step(opt, cfg.max_grad_norm)  # type: ignore[assignment]
            steps += 1
            for key, value in metrics.items():  # tensors from autograd (no sync), floats from a kernel
                sums[key] = sums[key] + value if key in sums else value
        if stopped:
            break
    k = max(steps, 1)
    means = {key: value / k for key, value in read_metrics(sums).items()}
    return {
        **means,
        "value/explained_variance": explained_variance(batch.values, batch.returns),
        "grad/norm": float(grad_sum) / k,
        "train/lr": lr,
        "train/clip_range": cfg.clip_at(progress),
        "train/minibatch_steps": float(steps),
    }
