"""Native batched environments in torch: thousands of envs stepped as tensors, on CPU or CUDA.

``CartPole-v1`` reproduces Gymnasium's dynamics operation for operation in float64 (the same
Euler step, thresholds, reward and 500-step limit), with same-step autoreset and the true final
observation. Resets are uniform in [-0.05, 0.05]^4 as in Gymnasium, from the env's own stream.

On CPU the arithmetic runs in NumPy (about a microsecond an op where a small torch op costs
several) and hands torch tensors to the collector; on CUDA it runs in torch. Float32
observations, rewards and flags equal Gymnasium's; the float64 state may differ in its last
bit where torch's sin/cos and NumPy's disagree by an ulp.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from ascent.distributions import ActionSpec
from ascent.envs import Step
from ascent.errors import AscentError

__all__ = ["CartPoleTorch", "make_native", "NATIVE_ENVS"]


class CartPoleTorch:
    env_id = "CartPole-v1"
    reward_threshold: float | None = 475.0
    obs_dim = 4
    image: dict | None = None
    action = ActionSpec("discrete", n=2)

    gravity = 9.8
    masscart = 1.0
    masspole = 0.1
    total_mass = masspole + masscart
    length = 0.5
    polemass_length = masspole * length
    force_mag = 10.0
    tau = 0.02
    theta_threshold = 12 * 2 * math.pi / 360
    x_threshold = 2.4

    def __init__(self, num_envs: int, device: torch.device | str = "cpu", max_episode_steps: int = 500) -> None:
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.max_episode_steps = max_episode_steps
        self.on_cpu = self.device.type == "cpu"
        if self.on_cpu:
            self.rng = np.random.default_rng()
            self.state: Any = np.zeros((num_envs, 4))
            self.steps: Any = np.zeros(num_envs, dtype=np.int64)
        else:
            self.generator = torch.Generator(device=self.device)
            self.state = torch.zeros(num_envs, 4, dtype=torch.float64, device=self.device)
            self.steps = torch.zeros(num_envs, dtype=torch.int64, device=self.device)
        self._reward = torch.ones(num_envs, dtype=torch.float32, device=self.device)

    def _draw(self, n: int) -> Any:
        if self.on_cpu:
            return self.rng.uniform(-0.05, 0.05, size=(n, 4))
        u = torch.rand(n, 4, dtype=torch.float64, device=self.device, generator=self.generator)
        return u * 0.1 - 0.05

    def _tensor(self, x: Any) -> torch.Tensor:
        return torch.from_numpy(x.astype(np.float32)) if self.on_cpu else x.float()

    def reset(self, seed: int | list[int] | None = None) -> torch.Tensor:
        if seed is not None:
            if self.on_cpu:
                self.rng = np.random.default_rng(seed)  # a list of ints seeds one SeedSequence
            else:
                self.generator.manual_seed(seed if isinstance(seed, int) else hash(tuple(seed)) % 2**63)
        self.state = self._draw(self.num_envs)
        self.steps = self.steps * 0
        return self._tensor(self.state)

    def dynamics(self, state: Any, action: Any) -> tuple[Any, Any]:
        """One Euler step of every env from ``state`` [N, 4] (NumPy or torch); returns (state, terminated)."""
        xp: Any = np if isinstance(state, np.ndarray) else torch
        x, x_dot, theta, theta_dot = (state[:, i] for i in range(4))
        force = xp.where(action == 1, self.force_mag, -self.force_mag)
        costheta = xp.cos(theta)
        sintheta = xp.sin(theta)
        temp = (force + self.polemass_length * xp.square(theta_dot) * sintheta) / self.total_mass
        thetaacc = (self.gravity * sintheta - costheta * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * xp.square(costheta) / self.total_mass)
        )
        xacc = temp - self.polemass_length * thetaacc * costheta / self.total_mass
        new = xp.stack((x + self.tau * x_dot, x_dot + self.tau * xacc,
                        theta + self.tau * theta_dot, theta_dot + self.tau * thetaacc), -1)
        terminated = (xp.abs(new[:, 0]) > self.x_threshold) | (xp.abs(new[:, 2]) > self.theta_threshold)
        return new, terminated

    def step(self, actions: torch.Tensor) -> Step:
        a = actions.cpu().numpy() if self.on_cpu else actions.to(self.device)
        new, terminated = self.dynamics(self.state, a)
        self.steps = self.steps + 1
        truncated = self.steps >= self.max_episode_steps
        done = terminated | truncated
        next_obs = self._tensor(new)
        obs = next_obs
        if done.any():
            new = new.copy() if self.on_cpu else new.clone()
            new[done] = self._draw(int(done.sum()))
            self.steps[done] = 0
            obs = self._tensor(new)
        self.state = new
        if self.on_cpu:
            terminated, truncated = torch.from_numpy(terminated), torch.from_numpy(truncated)
        return Step(obs=obs, next_obs=next_obs, reward=self._reward.clone(), terminated=terminated, truncated=truncated)

    def get_state(self) -> dict[str, Any]:
        if self.on_cpu:
            rng = self.rng.bit_generator.state
            return {"state": self.state.tolist(), "steps": self.steps.tolist(), "rng": rng}
        return {"state": self.state.cpu().tolist(), "steps": self.steps.cpu().tolist(),
                "generator": self.generator.get_state().tolist()}

    def set_state(self, state: dict[str, Any]) -> None:
        if self.on_cpu:
            self.state = np.asarray(state["state"], dtype=np.float64)
            self.steps = np.asarray(state["steps"], dtype=np.int64)
            self.rng.bit_generator.state = state["rng"]
            return
        self.state = torch.tensor(state["state"], dtype=torch.float64, device=self.device)
        self.steps = torch.tensor(state["steps"], dtype=torch.int64, device=self.device)
        self.generator.set_state(torch.tensor(state["generator"], dtype=torch.uint8))

    def close(self) -> None:
        pass


NATIVE_ENVS: dict[str, type] = {"CartPole-v1": CartPoleTorch}


def make_native(env_id: str, num_envs: int, device: torch.device | str = "cpu") -> Any:
    if env_id not in NATIVE_ENVS:
        raise AscentError(
            f"env_backend='torch' has no native {env_id!r}; native envs: {', '.join(NATIVE_ENVS)}. "
            "Use env_backend='gymnasium'"
        )
    return NATIVE_ENVS[env_id](num_envs, device=device)
