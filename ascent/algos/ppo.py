"""PPO (Schulman et al., 2017): several epochs of minibatch steps on the clipped surrogate.

The ratio r = pi(a|s) / pi_old(a|s) is clipped to [1 - eps, 1 + eps] where it would move the
objective further in the advantage's direction, so no update strays far from the old policy.
"""

from __future__ import annotations

import torch

from ascent.algos.common import Batch, adam, clip_and_step, explained_variance, gae_batch, minibatches, normalize
from ascent.config import PPOConfig
from ascent.kernels import ActorCriticStepKernel
from ascent.losses import approx_kl, clipped_surrogate_loss_grad, entropy_bonus_grad, value_loss_grad
from ascent.policy import ActorCritic
from ascent.rollout import Rollout

Config = PPOConfig


def make_optimizers(policy: ActorCritic, cfg: PPOConfig) -> dict[str, torch.optim.Optimizer]:
    return {"all": adam(policy.stacked_parameters(), lr=cfg.lr, eps=1e-5)}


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
    # Metrics accumulate as tensors and are read once at the end: a .item() per minibatch is a
    # synchronisation (on CUDA) and a Python round trip (everywhere).
    sums = torch.zeros(6, device=batch.obs.device)
    steps, stopped = 0, False
    kernel = policy.step_kernel()  # the compiled minibatch gradient, where it covers this policy
    whole = cfg.minibatch_size >= len(batch)  # one minibatch: the whole batch, no shuffled copy
    # the kernel standardises each minibatch's advantages itself; the tensor path does it here,
    # once for a whole-batch update, whose every epoch sees the same advantages
    standardise = cfg.normalize_advantages and kernel is None
    whole_adv = normalize(batch.advantages) if whole and standardise else batch.advantages
    for _ in range(cfg.epochs):
        for idx in [None] if whole else minibatches(len(batch), cfg.minibatch_size, batch.obs.device):
            mb = batch if idx is None else batch[idx]
            if idx is None:
                adv = whole_adv
            else:
                adv = normalize(mb.advantages) if standardise else mb.advantages
            opt.zero_grad(set_to_none=True)
            metrics = _minibatch_gradient(policy, kernel, mb, adv, clip, cfg)  # pg, vf, entropy, kl, clipped
            if cfg.target_kl > 0 and float(metrics[3]) > 1.5 * cfg.target_kl:
                stopped = True  # this minibatch already strays too far: stop before stepping
                break
            grad = clip_and_step(opt, cfg.max_grad_norm)
            steps += 1
            sums[:5] += metrics
            sums[5] += grad
        if stopped:
            break
    k = max(steps, 1)
    pg_mean, vf_mean, ent_mean, kl_mean, clip_mean, grad_mean = (sums / k).tolist()
    return {
        "loss/policy": pg_mean,
        "loss/value": vf_mean,
        "policy/entropy": ent_mean,
        "policy/approx_kl": kl_mean,
        "policy/clip_fraction": clip_mean,
        "value/explained_variance": explained_variance(batch.values, batch.returns),
        "grad/norm": grad_mean,
        "train/lr": lr,
        "train/clip_range": clip,
        "train/minibatch_steps": float(steps),
    }


def _minibatch_gradient(policy: ActorCritic, kernel: ActorCriticStepKernel | None, mb: Batch, adv: torch.Tensor,
                        clip: float, cfg: PPOConfig) -> torch.Tensor:
    """Accumulate the gradient of pg + vf_coef * vf - ent_coef * entropy into the parameters'
    ``.grad``; return [pg, vf, mean entropy, approx KL, clip fraction] before the step.

    With the compiled kernel (``adv`` then raw: it standardises them itself when configured) the
    whole computation is one call; otherwise the losses' derivatives are in closed form and the
    networks' backward is ``evaluate_actions_vjp``'s.
    """
    if kernel is not None:
        return kernel(mb.obs, mb.actions, mb.log_probs, adv, mb.returns, mb.values, ppo_clip=clip,
                      clip_vf=cfg.clip_range_vf, vf_coef=cfg.vf_coef, ent_coef=cfg.ent_coef,
                      normalize_advantages=cfg.normalize_advantages)
    log_probs, entropies, values, backward = policy.evaluate_actions_vjp(mb.obs, mb.actions)
    assert values is not None
    with torch.no_grad():
        pg, ratio, g_log_probs = clipped_surrogate_loss_grad(log_probs, mb.log_probs, adv, clip)
        vf, g_values = value_loss_grad(values, mb.returns, mb.values, cfg.clip_range_vf)
        entropy = entropies.mean()
        kl = approx_kl(log_probs - mb.log_probs)
        clipped = ((ratio - 1.0).abs() > clip).float().mean()
    backward(g_log_probs, entropy_bonus_grad(entropies, cfg.ent_coef), cfg.vf_coef * g_values)
    return torch.stack([pg, vf, entropy, kl, clipped])
