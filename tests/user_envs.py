"""A user's own env module, used through Gymnasium's 'module:EnvName-vN' form."""

import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

# The own-env tutorial's Corridor (docs/examples/corridor.py) registers itself as Corridor-v0.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "docs" / "examples"))
import corridor  # noqa: E402,F401


class DictAction(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (2,), np.float32)
    action_space = gym.spaces.Dict({"move": gym.spaces.Discrete(2), "speed": gym.spaces.Box(0, 1, (1,))})

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), 0.0, True, False, {}


class TextObs(gym.Env):
    observation_space = gym.spaces.Text(8)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return "hello", {}

    def step(self, action):
        return "hello", 0.0, True, False, {}


class NaNObs(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return np.zeros(2, np.float32), {}

    def step(self, action):
        self.t += 1
        obs = np.full(2, np.nan if self.t == 7 else 0.0, np.float32)
        return obs, 1.0, False, False, {}


gym.register("DictAction-v0", entry_point=DictAction)
gym.register("TextObs-v0", entry_point=TextObs)
class NaNThenCrash(NaNObs):
    """NaNObs whose step after the NaN fails, as an env whose state has gone non-finite may."""

    def step(self, action):
        if self.t == 7:
            raise ValueError("cannot step from a non-finite state")
        return super().step(action)


gym.register("NaNObs-v0", entry_point=NaNObs, max_episode_steps=50)
gym.register("NaNThenCrash-v0", entry_point=NaNThenCrash, max_episode_steps=50)
