"""A user's own env module, used through Gymnasium's 'module:EnvName-vN' form."""

import gymnasium as gym
import numpy as np


class MultiDiscreteAction(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (2,), np.float32)
    action_space = gym.spaces.MultiDiscrete([2, 3])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), 0.0, True, False, {}


class Corridor(gym.Env):
    """Walk right to the goal at x = 4 (reward 1 there), within 20 steps."""

    observation_space = gym.spaces.Box(0, 4, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = 0
        return np.array([self.x], np.float32), {}

    def step(self, action):
        self.x = max(0, self.x + (1 if int(action) == 1 else -1))
        done = self.x >= 4
        return np.array([self.x], np.float32), float(done), done, False, {}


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


gym.register("MultiDiscreteAction-v0", entry_point=MultiDiscreteAction)
gym.register("Corridor-v0", entry_point=Corridor, max_episode_steps=20)
gym.register("NaNObs-v0", entry_point=NaNObs, max_episode_steps=50)
