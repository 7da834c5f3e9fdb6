"""Walk right along a corridor to the goal at x = 4; reward 1 on arrival."""

import gymnasium as gym
import numpy as np


class Corridor(gym.Env):
    observation_space = gym.spaces.Box(0, 4, (1,), np.float32)
    action_space = gym.spaces.Discrete(2)  # 0: left, 1: right

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = 0
        return np.array([self.x], np.float32), {}

    def step(self, action):
        self.x = max(0, self.x + (1 if int(action) == 1 else -1))
        arrived = self.x >= 4
        return np.array([self.x], np.float32), float(arrived), arrived, False, {}


gym.register("Corridor-v0", entry_point=Corridor, max_episode_steps=20)
