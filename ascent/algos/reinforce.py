"""REINFORCE (Williams, 1992): grad J = E[grad log pi(a_t|s_t) * (G_t - b(s_t))].

G_t is the discounted reward-to-go of a complete Monte Carlo episode; the optional baseline
b(s) = V(s) is a critic fitted to G_t alongside. One gradient step per batch of episodes.
"""

from __future__ import annotations

import torch

from ascent.accel import Gradient, read_metrics
from ascent.algos.common import Batch, adam, clip_and_step, make_batch, normalize
from ascent.config import ReinforceConfig
from ascent.losses import policy_gradient_loss, value_loss
from ascent.policy import ActorCritic
from ascent.returns import discounted_returns
from ascent.rollout import Rollout

Config = ReinforceConfig


def make_optimizers(policy: ActorCritic, cfg: ReinforceConfig) -> dict[str, torch.optim.Optimizer]:
    return {"all": adam(policy.parameters(), lr=cfg.lr)}


def estimate(rollout: Rollout, cfg: ReinforceConfig) -> Batch:
    assert rollout.values is not None and rollout.next_values is not None
    rewards = rollout.rewards
    if cfg.bootstrap_truncated:
        # A time limit is not a terminal state: stand in V(final obs) for the unseen rewards.
        rewards = rewards + cfg.gamma * rollout.next_values * rollout.truncated
    returns = discounted_returns(rewards, rollout.dones, cfg.gamma)
    batch = make_batch(rollout, returns - rollout.values, returns)
    if cfg.normalize == "returns":  # the seed's choice: standardise G, then subtract V
        batch.returns = normalize(batch.returns)
        batch.advantages = batch.returns - batch.values
    elif cfg.normalize == "advantages":
        batch.advantages = normalize(batch.advantages)
    return batch


def loss(policy: ActorCritic, batch: Batch, cfg: ReinforceConfig, progress: float = 0.0
         ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L = -E[log pi(a_t|s_t) (G_t - b(s_t))] - ent_coef * E[H] (+ vf_coef * E[(V(s_t) - G_t)^2] with
    the value baseline); the advantage G_t - b(s_t) is a fixed weight, so the policy term never
    trains the critic. The metrics are detached."""
    log_probs, entropy, values = policy.evaluate_actions(batch.obs, batch.actions)
    policy_loss = policy_gradient_loss(log_probs, batch.advantages)
    total = policy_loss - cfg.ent_coef * entropy.mean()
    metrics = {"loss/policy": policy_loss.detach(), "policy/entropy": entropy.mean().detach()}
    if values is not None:
        value = value_loss(values, batch.returns)
        total = total + cfg.vf_coef * value
        metrics["loss/value"] = value.detach()
    metrics["loss/total"] = total.detach()
    return total, metrics


def update(
    policy: ActorCritic,
    optimizers: dict[str, torch.optim.Optimizer],
    batch: Batch,
    cfg: ReinforceConfig,
    progress: float,
    gradient: Gradient | None = None,
) -> dict[str, float]:
    """One gradient step on ``loss`` over the batch of complete episodes."""
    gradient = gradient or Gradient(loss, policy, cfg)
    opt = optimizers["all"]
    opt.zero_grad(set_to_none=True)
    metrics = gradient(batch, progress)
    grad_norm = float(clip_and_step(opt, cfg.max_grad_norm))
    out = read_metrics(metrics)
    out["grad/norm"] = grad_norm
    return out
