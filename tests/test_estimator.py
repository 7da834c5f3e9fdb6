"""REINFORCE's gradient estimate against the exact gradient of a tabular MDP (by DP + autograd)."""

import gymnasium as gym
import numpy as np
import torch

from ascent.algos import reinforce
from ascent.build import build_policy
from ascent.config import make_config
from ascent.envs import make_env
from ascent.envs.toy import exact_objective
from ascent.rollout import Collector, add_values

H = 3  # the MDP's horizon: every episode has exactly H steps


def _setup(baseline: str, seed: int = 0):
    torch.manual_seed(seed)
    g = torch.Generator().manual_seed(seed)
    cfg = make_config("reinforce", "ascent/TabularMDP-v0",
                      {"baseline": baseline, "normalize": "none", "gamma": 1.0, "episodes_per_update": 16,
                       "hidden_sizes": [16], "activation": "tanh"}, preset=None)
    env = make_env(cfg.env_id, cfg.num_envs)
    policy = build_policy(cfg, env.obs_dim, env.action)
    # Move away from the near-uniform initial policy so the gradient is far from zero.
    with torch.no_grad():
        for p in policy.actor_parameters():
            p.copy_(torch.randn(p.shape, generator=g))
    return cfg, env, policy


def _exact_gradient(env, policy) -> torch.Tensor:
    mdp = gym.make("ascent/TabularMDP-v0").unwrapped
    obs = torch.eye(env.obs_dim)
    probs = policy.dist(obs).probs
    J = exact_objective(mdp, probs.double())
    return torch.cat([g.reshape(-1) for g in torch.autograd.grad(J, policy.actor_parameters())]).double()


def _fit_critic(policy, collector, cfg, steps=150):
    opt = torch.optim.Adam(policy.critic_parameters(), lr=0.02)
    for _ in range(steps):
        batch = reinforce.estimate(add_values(policy, collector.collect_episodes()), cfg)
        loss = ((policy.value(batch.obs) - batch.returns) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def _estimates(cfg, env, policy, batches: int, fit: bool) -> torch.Tensor:
    collector = Collector(env, policy, seed=1, gamma=cfg.gamma)
    if fit:
        _fit_critic(policy, collector, cfg)
    params = policy.actor_parameters()
    out = []
    for _ in range(batches):
        batch = reinforce.estimate(add_values(policy, collector.collect_episodes()), cfg)
        loss, _ = reinforce.loss(policy, batch, cfg)
        grads = torch.autograd.grad(loss, params)  # the value term reaches no actor weight
        # The loss averages over K*H steps; -H * grad is the per-episode estimate of grad J.
        out.append(-H * torch.cat([g.reshape(-1) for g in grads]))
    return torch.stack(out).double()


def _check_unbiased(est: torch.Tensor, exact: torch.Tensor) -> None:
    mean = est.mean(0)
    stderr = est.std(0) / np.sqrt(est.shape[0])
    g = torch.Generator().manual_seed(0)
    dirs = torch.cat([exact[None] / exact.norm(), torch.randn(5, exact.numel(), generator=g, dtype=torch.float64)])
    for u in dirs:
        se = float((est @ u).std() / np.sqrt(est.shape[0]))
        assert abs(float(mean @ u - exact @ u)) < 4.5 * se + 1e-6, (float(mean @ u), float(exact @ u), se)
    cos = float(mean @ exact / (mean.norm() * exact.norm()))
    assert cos > 0.95, cos
    assert stderr.max() < exact.abs().max()  # enough samples for the test to have power


def test_reinforce_without_baseline_is_unbiased():
    cfg, env, policy = _setup("none")
    exact = _exact_gradient(env, policy)
    _check_unbiased(_estimates(cfg, env, policy, 400, fit=False), exact)


def test_reinforce_with_value_baseline_is_unbiased_and_has_lower_variance():
    cfg_b, env_b, policy_b = _setup("value")
    exact = _exact_gradient(env_b, policy_b)
    est_b = _estimates(cfg_b, env_b, policy_b, 400, fit=True)
    _check_unbiased(est_b, exact)

    cfg_n, env_n, policy_n = _setup("none")
    torch.testing.assert_close(_exact_gradient(env_n, policy_n), exact)  # same actor, same target
    est_n = _estimates(cfg_n, env_n, policy_n, 400, fit=False)
    var_b = float(est_b.var(0).sum())
    var_n = float(est_n.var(0).sum())
    assert var_b < 0.8 * var_n, (var_b, var_n)
