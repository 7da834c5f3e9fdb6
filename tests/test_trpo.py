"""TRPO's conjugate gradient and its trust region."""

import torch

from ascent.algos import ALGORITHMS
from ascent.algos.trpo import conjugate_gradient
from ascent.config import make_config
from ascent.envs import make_env
from ascent.rollout import Collector, add_values
from ascent.train import build_policy


def test_conjugate_gradient_solves_spd_system():
    g = torch.Generator().manual_seed(0)
    M = torch.randn(20, 20, generator=g, dtype=torch.float64)
    A = M @ M.T + 0.5 * torch.eye(20, dtype=torch.float64)
    b = torch.randn(20, generator=g, dtype=torch.float64)
    x = conjugate_gradient(lambda v: A @ v, b, iters=100, tol=1e-28)
    torch.testing.assert_close(A @ x, b, rtol=1e-8, atol=1e-8)


def test_every_accepted_step_stays_in_the_trust_region():
    torch.manual_seed(0)
    for env_id in ("CartPole-v1", "Pendulum-v1"):
        cfg = make_config("trpo", env_id, {"num_envs": 2, "num_steps": 256, "minibatch_size": 128,
                                           "max_kl": 0.005, "critic_epochs": 2}, preset=None)
        env = make_env(env_id, cfg.num_envs)
        policy = build_policy(cfg, env.obs_dim, env.action)
        algo = ALGORITHMS["trpo"]
        opts = algo.make_optimizers(policy, cfg)
        collector = Collector(env, policy, seed=0, gamma=cfg.gamma)
        accepted = 0
        for _ in range(6):
            batch = algo.estimate(add_values(policy, collector.collect(cfg.num_steps)), cfg)
            before = [p.detach().clone() for p in policy.actor_parameters()]
            m = algo.update(policy, opts, batch, cfg, 0.0)
            moved = any(not torch.equal(a, p) for a, p in zip(before, policy.actor_parameters()))
            if m["policy/step_accepted"]:
                accepted += 1
                assert moved
                assert 0 < m["policy/kl"] <= cfg.max_kl
                assert m["policy/surrogate_improvement"] > 0
            else:
                assert not moved  # a rejected step restores the old policy exactly
        assert accepted >= 3
        env.close()
