"""Envs that break their own contract, one way each, registered for the 'hostile_envs:Name-v0' form."""

import gymnasium as gym
import numpy as np


class _Base(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (3,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(3, np.float32), {}

    def step(self, action):
        return np.zeros(3, np.float32), 1.0, False, False, {}


class WrongShape(_Base):
    def step(self, action):
        return np.zeros(5, np.float32), 1.0, False, False, {}


class WrongDtype(_Base):
    def step(self, action):
        return np.array(["a", "b", "c"]), 1.0, False, False, {}


class WrongResetShape(_Base):
    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(5, np.float32), {}


class StringReward(_Base):
    def step(self, action):
        return np.zeros(3, np.float32), "1.0", False, False, {}


class StepRaises(_Base):
    def step(self, action):
        raise RuntimeError("the simulator lost its connection")


class ResetRaises(_Base):
    def reset(self, *, seed=None, options=None):
        raise RuntimeError("the simulator is not running")


class Endless(_Base):
    """Never terminates, and is registered without a time limit."""


class _Masked(_Base):
    mask = np.array([1, 1], np.int8)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(3, np.float32), {"action_mask": np.array([1, 0], np.int8)}

    def step(self, action):
        return np.zeros(3, np.float32), 1.0, False, False, {"action_mask": self.mask}


class MaskAllowsNothing(_Masked):
    mask = np.array([0, 0], np.int8)


class MaskWrongLength(_Masked):
    mask = np.array([1, 1, 1], np.int8)


class MaskOnlyAtReset(_Masked):
    def step(self, action):
        return np.zeros(3, np.float32), 1.0, False, False, {}


for cls in (WrongShape, WrongDtype, WrongResetShape, StringReward, StepRaises, ResetRaises, MaskAllowsNothing, MaskWrongLength,
            MaskOnlyAtReset):
    gym.register(f"{cls.__name__}-v0", entry_point=cls, max_episode_steps=50)
gym.register("Endless-v0", entry_point=Endless)
