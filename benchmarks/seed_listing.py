"""The seed's REINFORCE-with-baseline listing, re-typed as the reference to beat.

Kept faithful on purpose (one episode per update, the softmax policy and value in one module,
returns standardised, advantage *not* detached, one Adam over both); ``detach=True`` fixes
only the advantage, to show that the fix alone is not what makes ascent solve CartPole.
"""

from __future__ import annotations

import time

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.optim as optim


class PolicyNetwork(nn.Module):
    def __init__(self, state_dim, action_dim, hidden_dim=128):
        super().__init__()
        self.policy = nn.Sequential(nn.Linear(state_dim, hidden_dim), nn.ReLU(),
                                    nn.Linear(hidden_dim, action_dim), nn.Softmax(dim=-1))
        self.value = nn.Sequential(nn.Linear(state_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, 1))

    def forward(self, state):
        return self.policy(state), self.value(state)


class REINFORCEAgent:
    def __init__(self, state_dim, action_dim, hidden_dim=128, lr=1e-3, gamma=0.99, detach=False):
        self.gamma = gamma
        self.detach = detach
        self.policy_net = PolicyNetwork(state_dim, action_dim, hidden_dim)
        self.optimizer = optim.Adam(self.policy_net.parameters(), lr=lr)
        self.states, self.actions, self.rewards = [], [], []

    def select_action(self, state):
        state = torch.tensor(state, dtype=torch.float32).unsqueeze(0)
        action_probs, _ = self.policy_net(state)
        dist = torch.distributions.Categorical(action_probs)
        action = dist.sample()
        return action.item(), dist.log_prob(action)

    def store_transition(self, state, action, reward):
        self.states.append(state)
        self.actions.append(action)
        self.rewards.append(reward)

    def compute_returns(self):
        returns, running = [], 0
        for reward in reversed(self.rewards):
            running = reward + self.gamma * running
            returns.insert(0, running)
        returns = torch.tensor(returns, dtype=torch.float32)
        return (returns - returns.mean()) / (returns.std() + 1e-8)

    def update(self):
        states = torch.tensor(np.array(self.states), dtype=torch.float32)
        actions = torch.tensor(self.actions, dtype=torch.int64)
        returns = self.compute_returns()
        action_probs, state_values = self.policy_net(states)
        log_probs = torch.distributions.Categorical(action_probs).log_prob(actions)
        advantage = returns - state_values.squeeze()
        if self.detach:
            advantage = advantage.detach()
        policy_loss = -torch.mean(log_probs * advantage)
        value_loss = nn.MSELoss()(state_values.squeeze(), returns)
        total_loss = policy_loss + 0.5 * value_loss
        self.optimizer.zero_grad()
        total_loss.backward()
        self.optimizer.step()
        self.states, self.actions, self.rewards = [], [], []
        return total_loss.item()


def train_seed_listing(seed: int, episodes: int = 1000, detach: bool = False) -> dict:
    """Run the listing's loop; returns solved flag, episodes, best 100-average, env steps, seconds."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    env = gym.make("CartPole-v1")
    agent = REINFORCEAgent(env.observation_space.shape[0], env.action_space.n, detach=detach)
    rewards, best, steps, solved_at = [], 0.0, 0, None
    start = time.perf_counter()
    for episode in range(episodes):
        state, _ = env.reset(seed=seed if episode == 0 else None)
        total, done = 0.0, False
        while not done:
            action, _ = agent.select_action(state)
            next_state, reward, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
            agent.store_transition(state, action, reward)
            state = next_state
            total += reward
            steps += 1
        agent.update()
        rewards.append(total)
        avg = float(np.mean(rewards[-100:]))
        if len(rewards) >= 100:
            best = max(best, avg)
        if avg >= 495 and len(rewards) >= 100:
            solved_at = episode + 1
            break
    seconds = time.perf_counter() - start
    env.close()
    return {"solved": solved_at is not None, "episodes": len(rewards), "best_avg100": best,
            "steps": steps, "seconds": seconds}
