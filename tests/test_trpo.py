"""TRPO's conjugate gradient and its trust region."""

import torch

from ascent.algos import ALGORITHMS
from ascent.algos.trpo import conjugate_gradient
from ascent.build import build_policy
from ascent.config import make_config
from ascent.envs import make_env
from ascent.rollout import Collector, add_values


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


def test_fisher_vector_product_is_the_kl_hessian_times_v():
    from torch.distributions import Categorical, kl_divergence
    from torch.func import functional_call, hessian

    from ascent.algos.trpo import fisher_vector_product

    torch.manual_seed(1)
    net = torch.nn.Sequential(torch.nn.Linear(3, 5), torch.nn.Tanh(), torch.nn.Linear(5, 4)).double()
    obs = torch.randn(50, 3, dtype=torch.float64)
    params = list(net.parameters())
    names = [n for n, _ in net.named_parameters()]
    with torch.no_grad():
        old = Categorical(logits=net(obs))
    product = fisher_vector_product(kl_divergence(old, Categorical(logits=net(obs))).mean(), params, damping=0.1)
    shapes = [p.shape for p in params]
    flat = torch.cat([p.detach().reshape(-1) for p in params])

    def kl_of(theta: torch.Tensor) -> torch.Tensor:
        chunks, i = [], 0
        for shape in shapes:
            n = shape.numel()
            chunks.append(theta[i:i + n].reshape(shape))
            i += n
        logits = functional_call(net, dict(zip(names, chunks)), (obs,))
        return kl_divergence(old, Categorical(logits=logits)).mean()

    H = hessian(kl_of)(flat)
    for seed in range(3):  # the graph is reused: every product must still be right
        v = torch.randn(flat.numel(), generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        torch.testing.assert_close(product(v), H @ v + 0.1 * v, rtol=1e-8, atol=1e-10)
