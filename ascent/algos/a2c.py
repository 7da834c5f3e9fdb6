"""A2C (Mnih et al., 2016, synchronous): one step on pg + vf_coef * value - ent_coef * entropy.

Advantages are GAE(lambda) over short n-step rollouts from many envs; lambda = 1 gives the
n-step return minus V(s), bootstrapped from the critic at the rollout's end and at time limits.
"""

from __future__ import annotations

import torch

from ascent.algos.common import Batch, adam, clip_and_step, explained_variance, gae_batch, rmsprop
from ascent.config import A2CConfig
from ascent.losses import entropy_bonus_grad, policy_gradient_loss_grad, value_loss_grad
from ascent.policy import ActorCritic
from ascent.rollout import Rollout, value_observations

Config = A2CConfig


def make_optimizers(policy: ActorCritic, cfg: A2CConfig) -> dict[str, torch.optim.Optimizer]:
    if cfg.optimizer == "rmsprop":
        return {"all": rmsprop(policy.stacked_parameters(), lr=cfg.lr, alpha=0.99, eps=1e-5)}
    return {"all": adam(policy.stacked_parameters(), lr=cfg.lr, eps=1e-5)}


def estimate(rollout: Rollout, cfg: A2CConfig) -> Batch:
    return gae_batch(rollout, cfg.gamma, cfg.gae_lambda, cfg.normalize_advantages)


def update_from_rollout(
    policy: ActorCritic, optimizers: dict[str, torch.optim.Optimizer], rollout: Rollout, cfg: A2CConfig, progress: float
) -> dict[str, float] | None:
    """``estimate`` and ``update`` in one compiled call (``ActorCriticStepKernel.estimate_and_step``):
    the kernel's forward pass gives V(s) for GAE as well as for the losses, so the critic runs
    once per rollout instead of twice, and no batch is built. None where the kernel does not
    cover this policy or rollout; the loop then takes ``add_values``, ``estimate`` and ``update``.
    """
    kernel = policy.step_kernel()
    if kernel is None or not rollout.complete:
        return None
    opt = optimizers["all"]
    opt.zero_grad(set_to_none=True)
    obs, dones = value_observations(rollout)  # the rows in the order the kernel reads them
    metrics, _, _, _ = kernel.estimate_and_step(
        obs, rollout.actions, rollout.rewards, rollout.terminated, dones, gamma=cfg.gamma, lam=cfg.gae_lambda,
        vf_coef=cfg.vf_coef, ent_coef=cfg.ent_coef, normalize_advantages=cfg.normalize_advantages)
    grad_norm = clip_and_step(opt, cfg.max_grad_norm)
    pg, vf, entropy, _, _, explained = metrics.tolist()
    return {
        "loss/total": pg + cfg.vf_coef * vf - cfg.ent_coef * entropy,
        "loss/policy": pg,
        "loss/value": vf,
        "policy/entropy": entropy,
        "value/explained_variance": explained,
        "grad/norm": float(grad_norm),
    }


def update(
    policy: ActorCritic, optimizers: dict[str, torch.optim.Optimizer], batch: Batch, cfg: A2CConfig, progress: float
) -> dict[str, float]:
    opt = optimizers["all"]
    opt.zero_grad(set_to_none=True)
    kernel = policy.step_kernel()  # the compiled minibatch gradient, where it covers this policy
    if kernel is not None:
        # advantages were standardised over the batch (if configured) by estimate()
        pg, vf, entropy = kernel(batch.obs, batch.actions, batch.log_probs, batch.advantages, batch.returns,
                                 batch.values, ppo_clip=None, vf_coef=cfg.vf_coef, ent_coef=cfg.ent_coef)[:3]
    else:
        # the losses and their derivatives in closed form; autograd runs only through the networks
        log_probs, entropies, values, backward = policy.evaluate_actions_vjp(batch.obs, batch.actions)
        assert values is not None
        with torch.no_grad():
            pg, g_log_probs = policy_gradient_loss_grad(log_probs, batch.advantages)
            vf, g_values = value_loss_grad(values, batch.returns)
            entropy = entropies.mean()
        backward(g_log_probs, entropy_bonus_grad(entropies, cfg.ent_coef), cfg.vf_coef * g_values)
    grad_ = float(clip_and_step(opt, cfg.max_grad_norm))
    pg_, vf_, ent_ = torch.stack([pg, vf, entropy]).tolist()  # one read
    return {
        "loss/total": pg_ + cfg.vf_coef * vf_ - cfg.ent_coef * ent_,
        "loss/policy": pg_,
        "loss/value": vf_,
        "policy/entropy": ent_,
        "value/explained_variance": explained_variance(batch.values, batch.returns),
        "grad/norm": grad_,
    }
