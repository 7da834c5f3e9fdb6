"""Native batched environments: thousands of envs stepped as arrays, on CPU or CUDA.

``CartPole-v1`` and ``Pendulum-v1`` reproduce Gymnasium's dynamics operation for operation in
float64 (the same integration step, thresholds, rewards and time limits; for Pendulum also the
float32 arithmetic Gymnasium does on the torque), with same-step autoreset and the true final
observation. Resets draw from Gymnasium's ranges, from the env's own stream.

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
from ascent.kernels import cartpole_step

__all__ = ["CartPoleTorch", "PendulumTorch", "make_native", "NATIVE_ENVS"]


class _NativeEnv:
    """State ``[N, D]`` in float64, a step counter per env, and same-step autoreset.

    A subclass gives ``state_dim``, ``reset_high`` (resets are uniform in [-high, high]),
    ``dynamics(state, action) -> (state, reward, terminated)`` and ``observe(state)``.
    """

    env_id: str
    reward_threshold: float | None
    obs_dim: int
    image: dict | None = None
    flatten_obs = False
    action: ActionSpec
    state_dim: int
    reset_high: tuple[float, ...]
    default_max_steps: int  # the registered env's time limit

    def __init__(self, num_envs: int, device: torch.device | str = "cpu", max_episode_steps: int = 0) -> None:
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.max_episode_steps = max_episode_steps or self.default_max_steps
        self.on_cpu = self.device.type == "cpu"
        if self.on_cpu:
            self.rng = np.random.default_rng()
            self.state: Any = np.zeros((num_envs, self.state_dim))
            self.steps: Any = np.zeros(num_envs, dtype=np.int64)
            self._high: Any = np.asarray(self.reset_high)
            self._low, self._width = -self._high, self._high - (-self._high)
        else:
            self.generator = torch.Generator(device=self.device)
            self.state = torch.zeros(num_envs, self.state_dim, dtype=torch.float64, device=self.device)
            self.steps = torch.zeros(num_envs, dtype=torch.int64, device=self.device)
            self._high = torch.tensor(self.reset_high, dtype=torch.float64, device=self.device)

    def _draw(self, n: int) -> Any:
        if self.on_cpu:
            # uniform(-high, high), value for value and draw for draw (NumPy computes low + (high -
            # low) * random()), without ``uniform``'s broadcasting of array bounds (~6 µs a call)
            draws = self.rng.random((n, self.state_dim))
            draws *= self._width
            draws += self._low
            return draws
        u = torch.rand(n, self.state_dim, dtype=torch.float64, device=self.device, generator=self.generator)
        return (u * 2 - 1) * self._high

    def _tensor(self, x: Any) -> torch.Tensor:
        return torch.from_numpy(np.asarray(x, dtype=np.float32)) if self.on_cpu else x.float()

    def observe(self, state: Any) -> Any:
        return state

    def dynamics(self, state: Any, action: Any) -> tuple[Any, Any, Any]:
        raise NotImplementedError

    def _actions(self, actions: torch.Tensor) -> Any:
        return actions.cpu().numpy() if self.on_cpu else actions.to(self.device)

    def reset(self, seed: int | list[int] | None = None) -> torch.Tensor:
        if seed is not None:
            if self.on_cpu:
                self.rng = np.random.default_rng(seed)  # a list of ints seeds one SeedSequence
            else:
                self.generator.manual_seed(seed if isinstance(seed, int) else hash(tuple(seed)) % 2**63)
        self.state = self._draw(self.num_envs)
        self.steps = self.steps * 0
        return self._tensor(self.observe(self.state))

    def step(self, actions: torch.Tensor) -> Step:
        new, reward, terminated = self.dynamics(self.state, self._actions(actions))
        self.steps = self.steps + 1
        truncated = self.steps >= self.max_episode_steps
        done = terminated | truncated
        next_obs = self._tensor(self.observe(new))
        obs = next_obs
        if done.any():
            new = new.copy() if self.on_cpu else new.clone()
            new[done] = self._draw(int(done.sum()))
            self.steps[done] = 0
            obs = self._tensor(self.observe(new))
        self.state = new
        if self.on_cpu:
            terminated, truncated = torch.from_numpy(terminated), torch.from_numpy(truncated)
        return Step(obs=obs, next_obs=next_obs, reward=self._tensor(reward), terminated=terminated, truncated=truncated)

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


class CartPoleTorch(_NativeEnv):
    env_id = "CartPole-v1"
    reward_threshold: float | None = 475.0
    obs_dim = 4
    action = ActionSpec("discrete", n=2)
    state_dim = 4
    reset_high = (0.05, 0.05, 0.05, 0.05)
    default_max_steps = 500
    _kernel: Any = None  # the compiled step (ascent.kernels), looked up on the first step
    _bound: Any = None  # (state, steps, their addresses) as last handed to the kernel

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in ("_kernel", "_bound")}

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

    def dynamics(self, state: Any, action: Any) -> tuple[Any, Any, Any]:
        """One Euler step of every env from ``state`` [N, 4] (NumPy or torch): (state, reward, terminated)."""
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
        return new, xp.ones_like(x), terminated

    def __init__(self, num_envs: int, device: torch.device | str = "cpu", max_episode_steps: int = 0) -> None:
        super().__init__(num_envs, device, max_episode_steps)
        # with the compiled step, fixed-length rollouts are written straight into the collector's
        # NumPy buffers (``step_into``): no tensor is made per step, as for Gymnasium's sync envs
        self.writes_arrays = bool(self._step_kernel())

    def _step_kernel(self) -> Any:
        if self._kernel is None:
            self._kernel = (cartpole_step() if self.on_cpu else None) or False  # False: none to be had
        return self._kernel

    def _compiled_step(self, actions: int, next_obs: int, terminated: np.ndarray, truncated: np.ndarray) -> int:
        """The compiled step on the addresses of int64 actions and float32 [N, 4] ``next_obs``, in
        place on the state; returns how many envs ended, whose state it leaves for the reset."""
        if self._bound is None or self._bound[0] is not self.state or self._bound[1] is not self.steps:
            # the kernel writes through raw pointers: the arrays must be what it reads them as
            self.state = np.ascontiguousarray(self.state, dtype=np.float64)
            self.steps = np.ascontiguousarray(self.steps, dtype=np.int64)
            self._bound = (self.state, self.steps, self.state.ctypes.data, self.steps.ctypes.data)
        return self._kernel(self.num_envs, self._bound[2], actions, self._bound[3], self.max_episode_steps,
                            next_obs, terminated.ctypes.data, truncated.ctypes.data)

    def _reset_ended(self, done: int, terminated: np.ndarray, truncated: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ended = terminated | truncated
        fresh = self._draw(done)
        self.state[ended] = fresh
        self.steps[ended] = 0
        return ended, fresh

    def step(self, actions: torch.Tensor) -> Step:
        if not self._step_kernel():
            return super().step(actions)
        # the same step in one compiled call (ascent.kernels), in place on the state: on a few envs
        # the NumPy version's thirty array ops cost more than the collector's policy
        n = self.num_envs
        acts = actions.to("cpu", torch.int64).contiguous()
        if acts.numel() != n:
            raise ValueError(f"{acts.numel()} actions for {n} envs")
        next_obs = torch.empty(n, 4)
        terminated = np.empty(n, dtype=bool)
        truncated = np.empty(n, dtype=bool)
        done = self._compiled_step(acts.data_ptr(), next_obs.data_ptr(), terminated, truncated)
        obs = next_obs
        if done:
            ended, fresh = self._reset_ended(done, terminated, truncated)
            reset_obs = next_obs.numpy().copy()
            reset_obs[ended] = fresh  # cast to float32 as the observation is
            obs = torch.from_numpy(reset_obs)
        return Step(obs=obs, next_obs=next_obs, reward=torch.ones(n), terminated=torch.from_numpy(terminated),
                    truncated=torch.from_numpy(truncated))

    def step_into(self, actions: np.ndarray, obs: np.ndarray, next_obs: np.ndarray, reward: np.ndarray,
                  terminated: np.ndarray, truncated: np.ndarray, check: bool = True) -> None:
        """``step`` written into NumPy rows (``actions`` int64 [N], ``obs``/``next_obs`` float32
        [N, 4], the rest [N]), value for value; CPU with the compiled step only (``writes_arrays``).
        CartPole's state stays finite, so ``check`` has nothing to check."""
        if not self.writes_arrays:
            raise RuntimeError("step_into needs the compiled CartPole step on the CPU")
        n = self.num_envs
        rows = ((actions, np.int64, (n,)), (obs, np.float32, (n, 4)), (next_obs, np.float32, (n, 4)),
                (terminated, np.bool_, (n,)), (truncated, np.bool_, (n,)))
        for a, dtype, shape in rows:
            if a.dtype != dtype or a.shape != shape or not a.flags.c_contiguous:
                raise ValueError(f"step_into takes C-contiguous {np.dtype(dtype).name} rows of shape {shape}, "
                                 f"got {a.dtype} {a.shape}")
        done = self._compiled_step(actions.ctypes.data, next_obs.ctypes.data, terminated, truncated)
        obs[:] = next_obs
        if done:
            ended, fresh = self._reset_ended(done, terminated, truncated)
            obs[ended] = fresh  # cast to float32 as the observation is
        reward[:] = 1.0

    def check_rows(self, next_obs: np.ndarray, rewards: np.ndarray) -> None:
        """Nothing to check: CartPole's observations and rewards are finite by construction."""


class PendulumTorch(_NativeEnv):
    """Gymnasium's Pendulum-v1 (g = 10): state (theta, theta_dot), observation
    (cos theta, sin theta, theta_dot), reward -(theta^2 + 0.1 theta_dot^2 + 0.001 u^2), 200 steps."""

    env_id = "Pendulum-v1"
    reward_threshold: float | None = None
    obs_dim = 3
    action = ActionSpec("box", shape=(1,), low=[-2.0], high=[2.0])
    state_dim = 2
    reset_high = (math.pi, 1.0)
    default_max_steps = 200

    g = 10.0
    m = 1.0
    l = 1.0  # noqa: E741 (Gymnasium's name)
    dt = 0.05
    max_speed = 8.0
    max_torque = 2.0

    def _actions(self, actions: torch.Tensor) -> Any:
        # As the Gymnasium adapter does: the env receives the float32 action clipped to its bounds.
        a = actions.reshape(self.num_envs).float()
        if self.on_cpu:
            return a.cpu().numpy().clip(-self.max_torque, self.max_torque)
        return a.to(self.device).clip(-self.max_torque, self.max_torque)

    def observe(self, state: Any) -> Any:
        xp: Any = np if isinstance(state, np.ndarray) else torch
        theta, theta_dot = state[:, 0], state[:, 1]
        return xp.stack((xp.cos(theta), xp.sin(theta), theta_dot), -1)

    def dynamics(self, state: Any, action: Any) -> tuple[Any, Any, Any]:
        """One step from ``state`` [N, 2] with float32 torques ``action`` [N]: (state, reward, terminated).

        The torque terms stay in float32 before joining the float64 state, as NumPy evaluates
        Gymnasium's ``0.001 * u**2`` and ``3.0 / (m * l**2) * u`` for a float32 ``u``."""
        xp: Any = np if isinstance(state, np.ndarray) else torch
        th, thdot = state[:, 0], state[:, 1]
        u = action
        normalized = ((th + math.pi) % (2 * math.pi)) - math.pi
        costs = normalized**2 + 0.1 * thdot**2 + 0.001 * (u**2)
        newthdot = thdot + (3 * self.g / (2 * self.l) * xp.sin(th) + 3.0 / (self.m * self.l**2) * u) * self.dt
        newthdot = newthdot.clip(-self.max_speed, self.max_speed)
        newth = th + newthdot * self.dt
        terminated = xp.zeros(th.shape, dtype=bool) if xp is np else torch.zeros_like(th, dtype=torch.bool)
        return xp.stack((newth, newthdot), -1), -costs, terminated


NATIVE_ENVS: dict[str, type] = {"CartPole-v1": CartPoleTorch, "Pendulum-v1": PendulumTorch}


def make_native(env_id: str, num_envs: int, device: torch.device | str = "cpu") -> Any:
    if env_id not in NATIVE_ENVS:
        raise AscentError(
            f"env_backend='torch' has no native {env_id!r}; native envs: {', '.join(NATIVE_ENVS)}. "
            "Use env_backend='gymnasium'"
        )
    return NATIVE_ENVS[env_id](num_envs, device=device)
