"""TRPO's conjugate gradient and its trust region."""

import torch

from ascent.algos import ALGORITHMS
from ascent.algos.trpo import conjugate_gradient
from ascent.build import build_policy
from ascent.config import make_config
from ascent.envs import make_env
from ascent.rollout import Collector, add_values


def _split(theta: torch.Tensor, shapes: list[torch.Size]) -> list[torch.Tensor]:
    """A flat parameter vector back into tensors of ``shapes`` (``parameters_to_vector``'s order)."""
    chunks, i = [], 0
    for shape in shapes:
        chunks.append(theta[i:i + shape.numel()].reshape(shape))
        i += shape.numel()
    return chunks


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
        logits = functional_call(net, dict(zip(names, _split(theta, shapes))), (obs,))
        return kl_divergence(old, Categorical(logits=logits)).mean()

    H = hessian(kl_of)(flat)
    for seed in range(3):  # the graph is reused: every product must still be right
        v = torch.randn(flat.numel(), generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
        torch.testing.assert_close(product(v), H @ v + 0.1 * v, rtol=1e-8, atol=1e-10)


def test_a_per_dimension_radius_is_max_kl_and_damping_times_the_action_dims():
    """sb3-contrib's TRPO (and so the zoo's ``target_kl`` and ``cg_damping``) puts its trust region
    on the KL averaged over action dimensions as well as states; ascent's is the paper's, the KL of
    the whole action distribution. The step sb3-contrib takes with (target_kl, cg_damping) on a
    d-dimensional Gaussian is ascent's with (d target_kl, d cg_damping): checked here against that
    formulation written out with a dense Hessian."""
    from torch.distributions import Normal, kl_divergence
    from torch.func import functional_call, hessian
    from torch.nn.utils import parameters_to_vector

    from ascent.algos.common import Batch
    from ascent.distributions import ActionSpec

    d, per_dim_kl, per_dim_damping = 3, 0.01, 0.1
    cfg = make_config("trpo", "Pendulum-v1", {"max_kl": d * per_dim_kl, "cg_damping": d * per_dim_damping,
                                              "cg_iters": 200, "critic_epochs": 1, "num_envs": 1, "num_steps": 64,
                                              "minibatch_size": 64, "hidden_sizes": [6]}, preset=None)
    torch.manual_seed(3)
    policy = build_policy(cfg, 4, ActionSpec("box", shape=(d,), low=[-1.0] * d, high=[1.0] * d)).double()
    obs = torch.randn(64, 4, dtype=torch.float64)
    with torch.no_grad():
        old = policy.dist(obs)
        actions = old.sample()
        # large advantages: the step does not depend on their scale, and the conjugate gradient's
        # tolerance is on the absolute residual, so a larger gradient is solved more exactly
        batch = Batch(obs, actions, old.log_prob(actions), 1e3 * torch.randn(64, dtype=torch.float64),
                      torch.randn(64, dtype=torch.float64), torch.zeros(64, dtype=torch.float64))
    old_normal = Normal(old.mean, old.stddev)  # per dimension, as sb3-contrib builds it

    params = policy.actor_parameters()
    names = {id(p): n for n, p in policy.named_parameters()}
    keys = ["policy." + names[id(p)] for p in params]  # as the wrapper below names them
    shapes = [p.shape for p in params]
    theta0 = parameters_to_vector(params).detach().clone()

    class Dist(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.policy = policy

        def forward(self, x: torch.Tensor):  # type: ignore[no-untyped-def]
            return self.policy.dist(x)

    wrapper = Dist()

    def dist_at(theta: torch.Tensor):  # type: ignore[no-untyped-def]
        return functional_call(wrapper, dict(zip(keys, _split(theta, shapes))), (obs,))

    def surrogate(theta: torch.Tensor) -> torch.Tensor:
        return (torch.exp(dist_at(theta).log_prob(actions) - batch.log_probs) * batch.advantages).mean()

    def per_dim_kl_of(theta: torch.Tensor) -> torch.Tensor:
        new = dist_at(theta)
        return kl_divergence(Normal(new.mean, new.stddev), old_normal).mean()  # over states and dimensions

    g = torch.func.grad(surrogate)(theta0)
    A = hessian(per_dim_kl_of)(theta0) + per_dim_damping * torch.eye(theta0.numel(), dtype=torch.float64)
    x = torch.linalg.solve(A, g)
    expected = torch.sqrt(2 * per_dim_kl / (x @ A @ x)) * x

    m = ALGORITHMS["trpo"].update(policy, ALGORITHMS["trpo"].make_optimizers(policy, cfg), batch, cfg, 0.0)
    assert m["policy/step_fraction"] == 1.0  # the full step, so the comparison is of the step itself
    torch.testing.assert_close(parameters_to_vector(params).detach() - theta0, expected, rtol=1e-5, atol=1e-9)


def test_a_multidiscrete_policys_kl_is_the_sum_over_its_parts_and_trpo_learns_one(tmp_path):
    """TRPO's trust region over independent components: KL(p || q) = sum_k KL(p_k || q_k)."""
    from torch.distributions import Categorical, kl_divergence

    import ascent
    from ascent.distributions import multi_categorical

    torch.manual_seed(0)
    p_logits, q_logits = torch.randn(5, 7), torch.randn(5, 7)
    got = kl_divergence(multi_categorical(p_logits, (3, 4)), multi_categorical(q_logits, (3, 4)))
    want = sum(kl_divergence(Categorical(logits=a), Categorical(logits=b))
               for a, b in zip(p_logits.split([3, 4], -1), q_logits.split([3, 4], -1)))
    assert torch.allclose(got, want)
    run = ascent.train("trpo", "ascent/DigitMatch-v0", seed=0, steps=4096, out=tmp_path / "r", progress=False,
                       overrides={"num_envs": 8, "num_steps": 64})
    assert ascent.evaluate(run.run_dir, episodes=100, seed=1, deterministic=True)["mean_return"] == 1.0
