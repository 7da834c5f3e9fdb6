"""Tensor-level helpers around a batched env: episode statistics and reward scaling."""

from __future__ import annotations

from typing import Any

import torch

from ascent.networks import RunningNorm

__all__ = ["EpisodeTracker", "RewardScaler"]


class EpisodeTracker:
    """Accumulates raw returns and lengths per env and reports each finished episode."""

    def __init__(self, num_envs: int, device: torch.device) -> None:
        self.returns = torch.zeros(num_envs, dtype=torch.float64, device=device)
        self.lengths = torch.zeros(num_envs, dtype=torch.int64, device=device)
        # on the CPU the counters are NumPy views of the same memory: a NumPy op on eight values
        # costs a fraction of a torch op's dispatch, and the collector calls this every step
        self._np = (self.returns.numpy(), self.lengths.numpy()) if self.returns.device.type == "cpu" else None

    def step(self, reward: torch.Tensor, done: torch.Tensor) -> list[tuple[float, int]]:
        # torch tensors, or on the CPU NumPy views of the same memory: the same ops either way
        returns: Any = self.returns
        lengths: Any = self.lengths
        r: Any = reward
        ended: Any = done
        if self._np is not None and reward.device.type == "cpu" and done.device.type == "cpu":
            (returns, lengths), r, ended = self._np, reward.numpy(), done.numpy()
        returns += r
        lengths += 1
        if not bool(ended.any()):
            return []
        finished = list(zip(returns[ended].tolist(), lengths[ended].tolist()))
        returns[ended] = 0.0
        lengths[ended] = 0
        return finished

    def clear(self) -> None:
        self.returns.zero_()
        self.lengths.zero_()

    def state(self) -> dict[str, Any]:
        return {"returns": self.returns.tolist(), "lengths": self.lengths.tolist()}

    def load(self, state: dict[str, Any]) -> None:
        self.returns.copy_(torch.tensor(state["returns"], dtype=torch.float64))
        self.lengths.copy_(torch.tensor(state["lengths"], dtype=torch.int64))


class RewardScaler:
    """Divides rewards by the running std of the discounted return (as SB3's VecNormalize)."""

    def __init__(self, num_envs: int, gamma: float, device: torch.device, clip: float = 10.0) -> None:
        self.gamma = gamma
        self.clip = clip
        self.ret = torch.zeros(num_envs, dtype=torch.float64, device=device)
        self.norm = RunningNorm((), clip=clip).to(device)

    def __call__(self, reward: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
        self.ret = self.ret * self.gamma + reward
        self.norm.update(self.ret)
        self.ret[done] = 0.0
        std = torch.sqrt(self.norm.var + 1e-8).to(reward.dtype)
        return (reward / std).clamp(-self.clip, self.clip)
