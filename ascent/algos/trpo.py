"""TRPO (Schulman et al., 2015): maximise the surrogate E[r A] subject to mean KL <= max_kl.

The step direction is F^-1 g (F the Fisher matrix, as the Hessian of the KL; g the surrogate's
gradient), found by conjugate gradient on Fisher-vector products; its length makes the
quadratic KL model equal max_kl; a backtracking line search accepts the first shrunken step
that improves the surrogate and keeps the true KL within the bound. The critic is fitted apart,
by ``critic_loss`` on minibatches: that is the minibatch gradient the loop's ``Gradient`` (and so
an accelerator) computes for TRPO.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch.distributions import Distribution, kl_divergence
from torch.nn.utils import vector_to_parameters

from ascent.accel import Gradient, Metrics
from ascent.algos.common import Batch, adam, explained_variance, gae_batch, minibatches
from ascent.config import TRPOConfig
from ascent.losses import value_loss
from ascent.policy import ActorCritic
from ascent.rollout import Rollout

Config = TRPOConfig


def flat(tensors: Sequence[torch.Tensor]) -> torch.Tensor:
    """The tensors end to end, each in its logical (row-major) order, as ``vector_to_parameters``
    writes them back: a CNN's gradients come out channels-last, which ``parameters_to_vector``
    cannot view flat."""
    return torch.cat([t.reshape(-1) for t in tensors])


def conjugate_gradient(
    matvec: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iters: int, tol: float = 1e-10
) -> torch.Tensor:
    """Solve A x = b for symmetric positive-definite A given only x -> A x."""
    x = torch.zeros_like(b)
    r = b.clone()
    p = b.clone()
    rr = r @ r
    for _ in range(iters):
        if rr < tol:
            break
        Ap = matvec(p)
        alpha = rr / (p @ Ap)
        x += alpha * p
        r -= alpha * Ap
        rr_new = r @ r
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def fisher_vector_product(mean_kl: torch.Tensor, params: list[torch.nn.Parameter], damping: float
                          ) -> Callable[[torch.Tensor], torch.Tensor]:
    """v -> (F + damping I) v, F the Hessian of ``mean_kl`` (the KL from the old policy, whose
    gradient and value vanish at the old parameters) with respect to ``params``, flattened."""
    # grad KL as a differentiable function of the parameters, built once: each product
    # F v = d(grad KL . v)/d theta is then one backward pass through this graph
    kl_grad = flat(torch.autograd.grad(mean_kl, params, create_graph=True))

    def product(v: torch.Tensor) -> torch.Tensor:
        return flat(torch.autograd.grad(kl_grad @ v, params, retain_graph=True)).detach() + damping * v

    return product


def make_optimizers(policy: ActorCritic, cfg: TRPOConfig) -> dict[str, torch.optim.Optimizer]:
    return {"critic": adam(policy.critic_parameters(), lr=cfg.lr)}


def estimate(rollout: Rollout, cfg: TRPOConfig) -> Batch:
    return gae_batch(rollout, cfg.gamma, cfg.gae_lambda, cfg.normalize_advantages)


def loss(policy: ActorCritic, batch: Batch, old_dist: Distribution) -> tuple[torch.Tensor, torch.Tensor]:
    """TRPO's problem: minimise L = -E[pi(a|s) / pi_old(a|s) A] subject to E[KL(pi_old || pi)] <= max_kl.
    Returns (L, the mean KL), both differentiable in the actor's parameters."""
    dist = policy.dist(batch.obs)
    ratio = torch.exp(dist.log_prob(batch.actions) - batch.log_probs)
    return -(ratio * batch.advantages).mean(), kl_divergence(old_dist, dist).mean()


def critic_loss(policy: ActorCritic, batch: Batch, cfg: TRPOConfig, progress: float = 0.0
                ) -> tuple[torch.Tensor, Metrics]:
    """The critic's regression: mean squared error of V(s) to the returns."""
    vf = value_loss(policy.value(batch.obs), batch.returns)
    return vf, {"loss/value": vf.detach()}


minibatch_loss = critic_loss
"""What ``ascent.accel.Gradient`` differentiates per minibatch for TRPO (its actor step is a solve)."""


def update(
    policy: ActorCritic, optimizers: dict[str, torch.optim.Optimizer], batch: Batch, cfg: TRPOConfig, progress: float,
    gradient: object | None = None,
) -> dict[str, float]:
    """One natural-gradient step on ``loss`` within the trust region, then the critic's epochs."""
    params = policy.actor_parameters()
    with torch.no_grad():
        old_dist = policy.dist(batch.obs)
    surrogate_loss, mean_kl = loss(policy, batch, old_dist)
    g = flat(torch.autograd.grad(-surrogate_loss, params, retain_graph=True))
    fisher_vector = fisher_vector_product(mean_kl, params, cfg.cg_damping)
    direction = conjugate_gradient(fisher_vector, g, cfg.cg_iters)
    quad = direction @ fisher_vector(direction)
    step_size = torch.sqrt(2.0 * cfg.max_kl / quad.clamp_min(1e-12))
    full_step = step_size * direction
    old_params = flat(params).detach().clone()
    old_surr = -surrogate_loss.item()

    accepted, kl_after, improvement, fraction = False, 0.0, 0.0, 1.0
    with torch.no_grad():
        for i in range(cfg.line_search_steps):
            fraction = cfg.line_search_shrink**i
            vector_to_parameters(old_params + fraction * full_step, params)
            new_loss, new_kl = loss(policy, batch, old_dist)
            kl_after = float(new_kl)
            improvement = -float(new_loss) - old_surr
            if kl_after <= cfg.max_kl and improvement > 0:
                accepted = True
                break
        if not accepted:
            vector_to_parameters(old_params, params)
            kl_after, improvement = 0.0, 0.0

    critic_opt = optimizers["critic"]
    gradient = gradient if isinstance(gradient, Gradient) else Gradient(critic_loss, policy, cfg)
    vf_sum: torch.Tensor | float = 0.0  # summed as a tensor where autograd gives one, read once
    n = 0
    for _ in range(cfg.critic_epochs):
        for mb in minibatches(batch, cfg.minibatch_size):
            critic_opt.zero_grad(set_to_none=False)  # (an accelerator adds into existing gradients)
            vf_sum = vf_sum + gradient(mb, progress)["loss/value"]
            critic_opt.step()
            n += 1
    with torch.no_grad():
        entropy = float(policy.dist(batch.obs).entropy().mean())
    return {
        "loss/policy": -old_surr - improvement,
        "loss/value": float(vf_sum) / max(n, 1),
        "policy/entropy": entropy,
        "policy/kl": kl_after,
        "policy/step_accepted": float(accepted),
        "policy/step_fraction": fraction if accepted else 0.0,
        "policy/surrogate_improvement": improvement,
        "value/explained_variance": explained_variance(batch.values, batch.returns),
    }
