"""Pieces shared by the algorithms: the flat batch, normalisation, diagnostics, GAE estimation."""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from ascent.returns import gae
from ascent.rollout import Rollout

__all__ = ["Batch", "make_batch", "gae_batch", "normalize", "explained_variance", "clip_grad", "clip_grad_tensor",
           "minibatches", "gae_estimate", "adam"]


@dataclass
class Batch:
    """Flat ``[B, ...]`` training data: the valid steps of a rollout with their estimates."""

    obs: torch.Tensor
    actions: torch.Tensor
    log_probs: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor  # value targets
    values: torch.Tensor  # V(s) at collection time

    def __len__(self) -> int:
        return self.obs.shape[0]

    def __getitem__(self, idx: torch.Tensor) -> Batch:
        return Batch(*(t[idx] for t in (self.obs, self.actions, self.log_probs, self.advantages, self.returns, self.values)))


def make_batch(rollout: Rollout, advantages: torch.Tensor, returns: torch.Tensor) -> Batch:
    m = rollout.valid
    assert rollout.values is not None
    return Batch(
        obs=rollout.obs[m],
        actions=rollout.actions[m],
        log_probs=rollout.log_probs[m],
        advantages=advantages[m],
        returns=returns[m],
        values=rollout.values[m],
    )


def gae_estimate(rollout: Rollout, gamma: float, lam: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and value targets (advantage + value) for a fixed-length rollout."""
    assert rollout.values is not None and rollout.next_values is not None
    adv = gae(rollout.rewards, rollout.values, rollout.next_values, rollout.terminated, rollout.dones, gamma, lam)
    return adv, adv + rollout.values


def gae_batch(rollout: Rollout, gamma: float, lam: float, normalize_advantages: bool) -> Batch:
    """The flat batch with GAE advantages, standardised over the whole batch if asked."""
    adv, returns = gae_estimate(rollout, gamma, lam)
    batch = make_batch(rollout, adv, returns)
    if normalize_advantages:
        batch.advantages = normalize(batch.advantages)
    return batch


def normalize(x: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Zero mean, unit std; a single element is only centred."""
    if x.numel() < 2:
        return x - x.mean()
    return (x - x.mean()) / (x.std() + eps)


def explained_variance(pred: torch.Tensor, target: torch.Tensor) -> float:
    """1 - Var[target - pred] / Var[target]; nan when the target is constant."""
    var = target.var(unbiased=False)
    return float("nan") if float(var) == 0 else float(1 - (target - pred).var(unbiased=False) / var)


def clip_grad(params: Sequence[nn.Parameter], max_norm: float) -> float:
    """Clips when ``max_norm > 0``; returns the norm before clipping."""
    return float(clip_grad_tensor(params, max_norm))


def clip_grad_tensor(params: Sequence[nn.Parameter], max_norm: float) -> torch.Tensor:
    """``clip_grad`` with the norm left as a tensor, for loops that read their metrics once."""
    if max_norm > 0:
        return nn.utils.clip_grad_norm_(params, max_norm, foreach=True)
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(())
    return torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))


def adam(params: Iterable[nn.Parameter], lr: float, eps: float = 1e-8) -> torch.optim.Adam:
    """Adam with the fused kernel where torch has one (CPU and CUDA): one call updates every
    parameter, where the default loops over them in Python, a real cost for small networks."""
    params = list(params)
    fused = all(p.device.type in ("cpu", "cuda") and p.dtype.is_floating_point for p in params)
    return torch.optim.Adam(params, lr=lr, eps=eps, fused=fused)


def minibatches(n: int, size: int, device: torch.device) -> Iterator[torch.Tensor]:
    """Shuffled index tensors of ``size`` covering ``range(n)`` (the last may be shorter)."""
    perm = torch.randperm(n, device=device)
    for start in range(0, n, size):
        yield perm[start : start + size]
