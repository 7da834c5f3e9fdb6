"""PPO (Schulman et al., 2017): several epochs of minibatch steps on the clipped surrogate.

The ratio r = pi(a|s) / pi_old(a|s) is clipped to [1 - eps, 1 + eps] where it would move the
objective further in the advantage's direction, so no update strays far from the old policy.
"""

from __future__ import annotations

import torch

from ascent.algos.common import Batch, clip_grad, explained_variance, gae_batch, minibatches, normalize
from ascent.config import PPOConfig
from ascent.losses import approx_kl, clipped_surrogate_loss, value_loss
from ascent.policy import ActorCritic
from ascent.rollout import Rollout

Config = PPOConfig


def make_optimizers(policy: ActorCritic, cfg: PPOConfig) -> dict[str, torch.optim.Optimizer]:
    return {"all": torch.optim.Adam(policy.parameters(), lr=cfg.lr, eps=1e-5)}


def estimate(rollout: Rollout, cfg: PPOConfig) -> Batch:
    # PPO standardises per minibatch, in update(), not over the whole batch.
    return gae_batch(rollout, cfg.gamma, cfg.gae_lambda, normalize_advantages=False)


def update(
    policy: ActorCritic, optimizers: dict[str, torch.optim.Optimizer], batch: Batch, cfg: PPOConfig, progress: float
) -> dict[str, float]:
    opt = optimizers["all"]
    lr = cfg.lr * (1.0 - progress) if cfg.anneal_lr else cfg.lr
    for group in opt.param_groups:
        group["lr"] = lr
    clip = cfg.clip_range * (1.0 - progress) if cfg.anneal_clip else cfg.clip_range
    params = list(policy.parameters())
    sums = {"pg": 0.0, "vf": 0.0, "ent": 0.0, "kl": 0.0, "clip": 0.0, "grad": 0.0}
    steps, stopped = 0, False
    for _ in range(cfg.epochs):
        for idx in minibatches(len(batch), cfg.minibatch_size, batch.obs.device):
            mb = batch[idx]
            adv = normalize(mb.advantages) if cfg.normalize_advantages else mb.advantages
            dist = policy.dist(mb.obs)
            log_probs = dist.log_prob(mb.actions)
            pg, ratio = clipped_surrogate_loss(log_probs, mb.log_probs, adv, clip)
            vf = value_loss(policy.value(mb.obs), mb.returns, mb.values, cfg.clip_range_vf)
            entropy = dist.entropy().mean()
            with torch.no_grad():
                kl = float(approx_kl(log_probs - mb.log_probs))
            if cfg.target_kl > 0 and kl > 1.5 * cfg.target_kl:
                stopped = True  # this minibatch already strays too far: stop before stepping
                break
            loss = pg + cfg.vf_coef * vf - cfg.ent_coef * entropy
            opt.zero_grad(set_to_none=True)
            loss.backward()
            sums["grad"] += clip_grad(params, cfg.max_grad_norm)
            opt.step()
            steps += 1
            sums["pg"] += pg.item()
            sums["vf"] += vf.item()
            sums["ent"] += entropy.item()
            sums["kl"] += kl
            sums["clip"] += float(((ratio - 1.0).abs() > clip).float().mean())
        if stopped:
            break
    k = max(steps, 1)
    return {
        "loss/policy": sums["pg"] / k,
        "loss/value": sums["vf"] / k,
        "policy/entropy": sums["ent"] / k,
        "policy/approx_kl": sums["kl"] / k,
        "policy/clip_fraction": sums["clip"] / k,
        "value/explained_variance": explained_variance(batch.values, batch.returns),
        "grad/norm": sums["grad"] / k,
        "train/lr": lr,
        "train/clip_range": clip,
        "train/minibatch_steps": float(steps),
    }
