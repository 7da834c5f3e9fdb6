"""Tensor-level helpers around a batched env: episode statistics and reward scaling."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ascent.networks import RunningNorm, clip_in_place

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
        if self._np is not None and reward.device.type == "cpu" and done.device.type == "cpu":
            return self.step_arrays(reward.numpy(), done.numpy())
        return self._step(self.returns, self.lengths, reward, done)

    def step_arrays(self, reward: np.ndarray, done: np.ndarray) -> list[tuple[float, int]]:
        """``step`` for NumPy rows, on a CPU tracker."""
        if self._np is None:
            raise RuntimeError("step_arrays needs a CPU tracker")
        return self._step(*self._np, reward, done)

    def step_rows(self, rewards: np.ndarray, dones: np.ndarray) -> list[tuple[float, int]]:
        """``step_arrays`` over the rows of [T, N] arrays in turn (the same sums in the same order);
        a rollout without an episode end takes one count and T additions."""
        if self._np is None:
            raise RuntimeError("step_rows needs a CPU tracker")
        if dones.any():
            return [e for r, d in zip(rewards, dones) for e in self._step(*self._np, r, d)]
        returns, lengths = self._np
        for r in rewards:
            returns += r
        lengths += len(rewards)
        return []

    @staticmethod
    def _step(returns: Any, lengths: Any, reward: Any, ended: Any) -> list[tuple[float, int]]:
        # torch tensors, or on the CPU NumPy views of the same memory: the same ops either way
        returns += reward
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

    def numpy_state(self) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray]] | None:
        """NumPy views of the running return and its norm's moments, writing through (for a compiled
        step, ``ascent.kernels``), or None where they are not on the CPU."""
        moments = self.norm.numpy_moments()
        if moments is None or self.ret.device.type != "cpu":
            return None
        return self.ret.numpy(), moments

    def __call__(self, reward: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
        if reward.device.type == "cpu" and self.ret.device.type == "cpu":
            # NumPy on views of the same memory, the same float64 and float32 operations: this runs
            # every env step, where a tensor op's dispatch costs more than its arithmetic
            ret = self.ret.numpy()
            ret *= self.gamma
            ret += reward.numpy()
            self.norm.update(self.ret)
            ret[done.numpy()] = 0.0
            r = reward.numpy()
            std_r = np.sqrt(self.norm.var.numpy() + 1e-8).astype(r.dtype)
            return torch.from_numpy(clip_in_place(r / std_r, self.clip).astype(r.dtype, copy=False))
        self.ret = self.ret * self.gamma + reward
        self.norm.update(self.ret)
        self.ret[done] = 0.0
        std = torch.sqrt(self.norm.var + 1e-8).to(reward.dtype)
        return (reward / std).clamp(-self.clip, self.clip)
