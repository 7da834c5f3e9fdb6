"""The compiled actor-critic step (``ascent.kernels``) as the accelerator of PPO's and A2C's loss().

It computes, in one C call over a minibatch, what autograd of ``ascent.algos.ppo.loss`` and
``ascent.algos.a2c.loss`` computes for a Categorical or MultiDiscrete policy (with or without an action
mask), a MultiBinary one (a Bernoulli per bit), or a diagonal Gaussian with a state-independent log-std (``GaussianHead``), whose actor and critic are ``mlp()``s
with the same hidden layers (tanh or ReLU), float32 on the CPU, held in one flat optimiser buffer
in ``parameter_order``. For A2C it also fuses the estimate: V(s) and GAE from the same forward
pass (``estimate_and_gradient``).
"""

from __future__ import annotations

import weakref
from typing import Any

import torch

from ascent.accel import Metrics, register
from ascent.accel.layout import StackedViews, stacked_views
from ascent.distributions import BernoulliHead, CategoricalHead, GaussianHead, MultiCategoricalHead
from ascent.kernels import ActorCriticStepKernel, load
from ascent.optim import storage_key
from ascent.rollout import Rollout, value_observations

# Config fields that do not enter one minibatch's gradient: how data is collected, estimated,
# split and stepped, and the network's shape (which supports() checks on the policy itself).
_OUTSIDE_THE_GRADIENT = frozenset({
    "env_id", "env_kwargs", "seed", "total_steps", "total_episodes", "target_return", "num_envs", "num_steps", "vector_mode", "env_workers",
    "env_backend", "gamma", "lr", "hidden_sizes", "critic_hidden_sizes", "activation", "normalize_obs", "scale_rewards", "max_grad_norm",
    "log_std_init", "checkpoint_every", "backend", "workers", "ray_address", "ray_restart_timeout", "tensorboard", "wandb", "wandb_project", "diagnose_every",
    "diagnose_batches", "diagnose_episodes", "torch_threads", "update_threads", "device", "gae_lambda", "share_encoder",
    "weight_init", "image_encoder", "eval_every", "eval_episodes", "eval_deterministic", "action_masks", "frame_stack",
})
_PPO_FIELDS = _OUTSIDE_THE_GRADIENT | {
    # implemented by the kernel
    "clip_range", "clip_range_vf", "anneal_clip", "vf_coef", "ent_coef", "normalize_advantages",
    # outside the gradient
    "minibatch_size", "epochs", "target_kl", "anneal_lr",
}
_A2C_FIELDS = _OUTSIDE_THE_GRADIENT | {"vf_coef", "ent_coef", "normalize_advantages", "optimizer", "anneal_lr"}


class CompiledActorCriticStep:
    """``ascent.kernels.ActorCriticStepKernel`` behind the accelerator interface."""

    def __init__(self, algo: str, known: frozenset[str]) -> None:
        self.algo = algo
        self.name = f"compiled {algo} step (ascent.kernels)"
        self.fields = known
        # per policy: its networks' parameters, the views and the kernel built over them (rebuilt
        # when a tensor moves: the key is checked at every call, the parameter list is not rebuilt)
        self._kernels: weakref.WeakKeyDictionary[
            Any, tuple[list[torch.nn.Parameter], StackedViews, ActorCriticStepKernel]] = weakref.WeakKeyDictionary()

    def supports(self, policy: Any, cfg: Any) -> str | None:
        if type(policy.head) not in (CategoricalHead, MultiCategoricalHead, BernoulliHead, GaussianHead):
            return f"covers Categorical, MultiDiscrete, MultiBinary and Gaussian heads, not {type(policy.head).__name__}"
        if load() is None:
            return "no compiled library (no C compiler, or ASCENT_KERNELS=0)"
        if self._kernel(policy) is None:
            return ("covers tanh/ReLU MLP actor and critic of equal hidden layers, float32 on the CPU, in one flat "
                    "optimiser buffer")
        return None

    def _kernel(self, policy: Any) -> ActorCriticStepKernel | None:
        if policy.critic is None or getattr(policy, "encoder", None) is not None:
            return None
        cached = self._kernels.get(policy)
        if cached is not None and cached[1].key == storage_key(cached[0]):
            return cached[2]
        views = stacked_views(policy.actor, policy.critic)
        if views is None or views.weights[0].dtype != torch.float32 or views.weights[0].device.type != "cpu":
            return None
        params = [*policy.actor.parameters(), *policy.critic.parameters()]
        log_std = None
        if isinstance(policy.head, GaussianHead):
            ls = policy.head.log_std
            if ls.grad is None or ls.dtype != torch.float32 or ls.device.type != "cpu":
                return None
            log_std = (ls.detach(), ls.grad)
            params.append(ls)
        kernel = ActorCriticStepKernel(views.weights, views.biases, views.grad_weights, views.grad_biases,
                                       views.actor_out, views.critic_out, views.activation, log_std,
                                       masked=policy.action.masked,
                                       parts=policy.head.nvec if isinstance(policy.head, MultiCategoricalHead) else None,
                                       bernoulli=isinstance(policy.head, BernoulliHead))
        self._kernels[policy] = (params, StackedViews(**{**vars(views), "key": storage_key(params)}), kernel)
        return kernel

    def gradient(self, policy: Any, batch: Any, cfg: Any, progress: float) -> Metrics | None:
        kernel = self._kernel(policy)
        if kernel is None:
            return None
        ppo = self.algo == "ppo"
        clip = cfg.clip_at(progress) if ppo else None
        m = kernel(batch.obs, batch.actions, batch.log_probs, batch.advantages, batch.returns, batch.values,
                   ppo_clip=clip, clip_vf=cfg.clip_range_vf if ppo else 0.0, vf_coef=cfg.vf_coef,
                   ent_coef=cfg.ent_coef, normalize_advantages=cfg.normalize_advantages)
        return _metrics(m, ppo)


class CompiledA2CStep(CompiledActorCriticStep):
    """The same kernel for A2C, which also fuses the estimate into the step."""

    def estimate_and_gradient(self, policy: Any, rollout: Rollout, cfg: Any, progress: float
                              ) -> tuple[Metrics, float] | None:
        """A2C's GAE estimate and loss gradient from one forward pass (None: not this rollout)."""
        kernel = self._kernel(policy)
        if kernel is None or not rollout.complete:
            return None
        obs, dones = value_observations(rollout)  # the rows in the order the kernel reads them
        m, _, _, _ = kernel.estimate_and_step(
            obs, rollout.actions, rollout.rewards, rollout.terminated, dones, gamma=cfg.gamma, lam=cfg.gae_lambda,
            vf_coef=cfg.vf_coef, ent_coef=cfg.ent_coef, normalize_advantages=cfg.normalize_advantages)
        explained = float(m[5]) if rollout.rewards.numel() > 1 else float("nan")
        return _metrics(m, False), explained


def _metrics(m: torch.Tensor, ppo: bool) -> Metrics:
    """The kernel's [pg, vf, entropy, approx KL, clip fraction, ...] under loss()'s names, as floats
    (the kernel's CPU result: one read, no tensor op per value)."""
    v = m.tolist()
    out = {"loss/policy": v[0], "loss/value": v[1], "policy/entropy": v[2]}
    if ppo:
        out["policy/approx_kl"], out["policy/clip_fraction"] = v[3], v[4]
    return out


PPO_STEP = register(CompiledActorCriticStep("ppo", _PPO_FIELDS))
A2C_STEP = register(CompiledA2CStep("a2c", _A2C_FIELDS))
