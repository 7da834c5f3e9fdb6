"""REINFORCE (Williams, 1992): grad J = E[grad log pi(a_t|s_t) * (G_t - b(s_t))].

G_t is the discounted reward-to-go of a complete Monte Carlo episode; the optional baseline
b(s) = V(s) is a critic fitted to G_t alongside. One gradient step per batch of episodes.
"""

from __future__ import annotations

import torch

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


def losses(policy: ActorCritic, batch: Batch, cfg: ReinforceConfig) -> dict[str, torch.Tensor]:
    log_probs, entropy, values = policy.evaluate_actions(batch.obs, batch.actions)
    out = {
        "policy": policy_gradient_loss(log_probs, batch.advantages),
        "entropy": entropy.mean(),
    }
    out["total"] = out["policy"] - cfg.ent_coef * out["entropy"]
    if values is not None:
        out["value"] = value_loss(values, batch.returns)
        out["total"] = out["total"] + cfg.vf_coef * out["value"]
    return out


def update(
    policy: ActorCritic,
    optimizers: dict[str, torch.optim.Optimizer],
    batch: Batch,
    cfg: ReinforceConfig,
    progress: float,
) -> dict[str, float]:
    opt = optimizers["all"]
    loss = losses(policy, batch, cfg)
    opt.zero_grad(set_to_none=True)
    loss["total"].backward()
    grad_norm = float(clip_and_step(opt, cfg.max_grad_norm))
    metrics = {
        "loss/total": loss["total"].item(),
        "loss/policy": loss["policy"].item(),
        "policy/entropy": loss["entropy"].item(),
        "grad/norm": grad_norm,
    }
    if "value" in loss:
        metrics["loss/value"] = loss["value"].item()
    return metrics
