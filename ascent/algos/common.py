"""Pieces shared by the algorithms: the flat batch, normalisation, diagnostics, GAE estimation."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch

from ascent.accel import gae
from ascent.optim import adam, clip_and_step, clip_grads, rmsprop
from ascent.rollout import Rollout

__all__ = ["Batch", "make_batch", "gae_batch", "normalize", "explained_variance", "clip_grads", "clip_and_step",
           "minibatches", "gae_estimate", "adam", "rmsprop"]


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

    def tensors(self) -> tuple[torch.Tensor, ...]:
        """The fields in their order."""
        return self.obs, self.actions, self.log_probs, self.advantages, self.returns, self.values

    def __getitem__(self, idx: torch.Tensor) -> Batch:
        return Batch(*(t[idx] for t in self.tensors()))

    def rows(self, start: int, stop: int) -> Batch:
        """Rows ``start:stop`` as views (no copy)."""
        return Batch(*(t[start:stop] for t in self.tensors()))


def make_batch(rollout: Rollout, advantages: torch.Tensor, returns: torch.Tensor) -> Batch:
    m = rollout.valid
    assert rollout.values is not None
    if rollout.complete or bool(m.all()):
        # a fixed-length rollout keeps every step: the flat views hold what the masks would select
        return Batch(*(t.reshape(-1, *t.shape[2:]) for t in (
            rollout.obs, rollout.actions, rollout.log_probs, advantages, returns, rollout.values)))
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
    # both variances in one op and one read: A2C logs this every few env steps
    var_target, var_error = torch.stack([target, target - pred]).var(1, unbiased=False).tolist()
    return float("nan") if var_target == 0 else 1 - var_error / var_target


def minibatches(batch: Batch, size: int) -> Iterator[Batch]:
    """One epoch of shuffled minibatches of ``size`` covering the batch (the last may be shorter):
    the batch gathered once in a random order, then cut into consecutive rows, which hold what
    gathering each minibatch's indices would, at one gather an epoch instead of one a minibatch."""
    perm = torch.randperm(len(batch), device=batch.obs.device)
    # index_select: what batch[perm] gathers, at half the cost of advanced indexing on the CPU
    shuffled = Batch(*(t.index_select(0, perm) for t in batch.tensors()))
    for start in range(0, len(batch), size):
        yield shuffled.rows(start, start + size)
