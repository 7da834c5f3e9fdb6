"""The compiled minibatch gradient equals autograd through the readable losses and networks, and
everything it does not cover falls back to the tensor code."""

from __future__ import annotations

import copy

import pytest
import torch

import ascent.kernels as kernels
from ascent.algos import ppo
from ascent.algos.common import Batch, adam
from ascent.config import PPOConfig
from ascent.distributions import ActionSpec, sample_categorical
from ascent.losses import approx_kl, clipped_surrogate_loss, policy_gradient_loss, value_loss
from ascent.policy import ActorCritic

B = 96


def _data(policy: ActorCritic, n_actions: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, policy.obs_dim, generator=g)
    actions = torch.randint(0, n_actions, (B,), generator=g)
    with torch.no_grad():
        log_probs, _, values = policy.evaluate_actions(obs, actions)
    assert values is not None
    old_log_probs = log_probs + 0.3 * torch.randn(B, generator=g)  # ratios leave the clip range
    old_values = values + 0.2 * torch.randn(B, generator=g)
    return obs, actions, old_log_probs, torch.randn(B, generator=g), torch.randn(B, generator=g), old_values


def _reference(policy: ActorCritic, data: tuple[torch.Tensor, ...], ppo_clip: float | None, clip_vf: float,
               vf_coef: float, ent_coef: float, normalize: bool) -> tuple[list[torch.Tensor], list[float]]:
    obs, actions, old_log_probs, adv, returns, old_values = data
    ref = copy.deepcopy(policy)
    if normalize:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    log_probs, entropy, values = ref.evaluate_actions(obs, actions)
    assert values is not None
    if ppo_clip is None:
        pg, kl, clipped = policy_gradient_loss(log_probs, adv), torch.tensor(0.0), torch.tensor(0.0)
    else:
        pg, ratio = clipped_surrogate_loss(log_probs, old_log_probs, adv, ppo_clip)
        kl = approx_kl(log_probs - old_log_probs)
        clipped = ((ratio - 1).abs() > ppo_clip).float().mean()
    vf = value_loss(values, returns, old_values, clip_vf)
    (pg + vf_coef * vf - ent_coef * entropy.mean()).backward()
    pg, vf, entropy = pg.detach(), vf.detach(), entropy.detach()
    grads = [p.grad for p in ref.stacked_parameters()]
    assert all(g is not None for g in grads)
    return grads, [float(pg.detach()), float(vf.detach()), float(entropy.mean().detach()), float(kl), float(clipped)]  # type: ignore[misc]


def _randomise(policy: ActorCritic) -> None:
    """Every weight and bias away from its initial value (zero biases, a tiny actor output layer),
    as they are after some training: a term the kernel dropped would not vanish here."""
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.3 * torch.randn_like(p))


CASES = [  # (hidden, activation, actions, ppo clip, value clip, vf_coef, ent_coef, normalise)
    ((64, 64), "tanh", 2, 0.2, 0.0, 0.5, 0.0, True),
    ((64, 64), "tanh", 3, 0.1, 0.3, 1.0, 0.01, True),
    ((32,), "relu", 4, 0.2, 0.0, 0.5, 0.05, False),
    ((16, 24, 8), "tanh", 2, None, 0.0, 0.25, 0.01, False),
    ((64, 64), "relu", 2, None, 0.0, 0.5, 0.0, True),
]


@pytest.mark.parametrize(("hidden", "activation", "n", "clip", "clip_vf", "vf_coef", "ent_coef", "normalize"), CASES)
def test_kernel_gradient_and_metrics_equal_autograd(hidden: tuple[int, ...], activation: str, n: int,
                                                     clip: float | None, clip_vf: float, vf_coef: float,
                                                     ent_coef: float, normalize: bool) -> None:
    torch.manual_seed(1)
    policy = ActorCritic(5, ActionSpec("discrete", n), hidden=hidden, activation=activation)
    _randomise(policy)
    data = _data(policy, n)
    want, want_metrics = _reference(policy, data, clip, clip_vf, vf_coef, ent_coef, normalize)
    opt = adam(policy.stacked_parameters(), lr=1e-3)
    kernel = policy.step_kernel()
    assert kernel is not None
    opt.zero_grad()
    metrics = kernel(*data, ppo_clip=clip, clip_vf=clip_vf, vf_coef=vf_coef, ent_coef=ent_coef,
                     normalize_advantages=normalize)
    for p, g in zip(policy.stacked_parameters(), want):
        assert p.grad is not None
        assert torch.allclose(p.grad, g, rtol=1e-4, atol=1e-6 * float(g.abs().max())), p.shape
    assert metrics.tolist() == pytest.approx(want_metrics, rel=1e-5, abs=1e-6)


def test_kernel_accumulates_into_existing_gradients() -> None:
    torch.manual_seed(2)
    policy = ActorCritic(4, ActionSpec("discrete", 2))
    opt = adam(policy.stacked_parameters(), lr=1e-3)
    kernel = policy.step_kernel()
    assert kernel is not None
    data = _data(policy, 2)
    opt.zero_grad()
    kernel(*data, ppo_clip=0.2)
    once = [p.grad.clone() for p in policy.stacked_parameters()]  # type: ignore[union-attr]
    kernel(*data, ppo_clip=0.2)
    for p, g in zip(policy.stacked_parameters(), once):
        assert torch.allclose(p.grad, 2 * g)  # type: ignore[arg-type]


def test_kernel_refuses_an_action_out_of_range() -> None:
    policy = ActorCritic(4, ActionSpec("discrete", 2))
    adam(policy.stacked_parameters(), lr=1e-3)
    kernel = policy.step_kernel()
    assert kernel is not None
    obs, actions, *rest = _data(policy, 2)
    actions[7] = 2
    with pytest.raises(ValueError, match=r"outside \[0, 2\)"):
        kernel(obs, actions, *rest, ppo_clip=0.2)


def test_what_the_kernel_does_not_cover_takes_the_tensor_path(monkeypatch: pytest.MonkeyPatch) -> None:
    box = ActorCritic(4, ActionSpec("box", shape=(1,), low=[-1.0], high=[1.0]))
    adam(box.stacked_parameters(), lr=1e-3)
    assert box.step_kernel() is None  # a Gaussian head
    unstacked = ActorCritic(4, ActionSpec("discrete", 2))
    torch.optim.Adam(unstacked.parameters())
    assert unstacked.step_kernel() is None  # not in a flat buffer: no stacked network
    elu = ActorCritic(4, ActionSpec("discrete", 2), activation="elu")
    adam(elu.stacked_parameters(), lr=1e-3)
    assert elu.step_kernel() is None
    wide = ActorCritic(4, ActionSpec("discrete", 2)).double()
    adam(wide.stacked_parameters(), lr=1e-3)
    assert wide.step_kernel() is None  # float64
    monkeypatch.setenv("ASCENT_KERNELS", "0")
    policy = ActorCritic(4, ActionSpec("discrete", 2))
    adam(policy.stacked_parameters(), lr=1e-3)
    assert policy.step_kernel() is None


def test_no_compiler_means_no_kernel_and_training_still_runs(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.setattr(kernels, "_loaded", None)
    monkeypatch.setattr(kernels, "_failed", False)
    monkeypatch.setenv("ASCENT_KERNEL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
    assert kernels.load() is None
    assert not list((tmp_path / "cache").glob("*"))  # no half-written library left behind
    policy = ActorCritic(4, ActionSpec("discrete", 2))
    cfg = PPOConfig(env_id="CartPole-v1", epochs=1)
    opts = ppo.make_optimizers(policy, cfg)
    assert policy.step_kernel() is None
    obs, actions, log_probs, adv, returns, values = _data(policy, 2)
    metrics = ppo.update(policy, opts, Batch(obs, actions, log_probs, adv, returns, values), cfg, progress=0.0)
    assert metrics["train/minibatch_steps"] == -(-B // cfg.minibatch_size)  # every minibatch stepped


def test_compiled_library_is_cached(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    monkeypatch.setenv("ASCENT_KERNEL_CACHE", str(tmp_path))
    first = kernels._compile()
    assert first is not None and first.parent == tmp_path
    stamp = first.stat().st_mtime_ns
    assert kernels._compile() == first and first.stat().st_mtime_ns == stamp  # not rebuilt


@pytest.mark.parametrize(("hidden", "activation", "n"), [((64, 64), "tanh", 2), ((32,), "relu", 5)])
def test_kernel_sample_draws_what_sample_categorical_draws(hidden: tuple[int, ...], activation: str, n: int) -> None:
    torch.manual_seed(3)
    policy = ActorCritic(4, ActionSpec("discrete", n), hidden=hidden, activation=activation)
    _randomise(policy)
    with torch.no_grad():
        policy.actor[-1].weight.mul_(10)  # confident logits, so the draws differ from uniform
    assert policy._sample_kernel() is not None
    obs = torch.randn(500, 4)
    with torch.no_grad():
        torch.manual_seed(11)
        actions, log_probs = policy.sample(obs)
        torch.manual_seed(11)
        want_actions, want_log_probs = sample_categorical(policy.actor(obs))
    assert torch.equal(actions, want_actions)  # the same uniforms pick the same actions
    assert torch.allclose(log_probs, want_log_probs, atol=1e-5)
    assert len(set(actions.tolist())) > 1


def test_rollout_sampler_draws_what_per_step_samples_draw() -> None:
    """``rollout_sampler`` (one torch.rand for the T steps, rows written in place) picks the
    actions and log-probs T calls of ``sample`` pick from the same generator state, bit for bit;
    bad buffers and rows out of range are refused, and it is None with gradients on."""
    import numpy as np

    torch.manual_seed(5)
    policy = ActorCritic(4, ActionSpec("discrete", 3), hidden=(16, 16))
    _randomise(policy)
    T, N = 7, 5
    obs = torch.randn(T + 1, N, 4).numpy()
    actions = np.zeros((T, N), dtype=np.int64)
    log_probs = np.zeros((T, N), dtype=np.float32)
    with torch.no_grad():
        torch.manual_seed(2)
        sample = policy.rollout_sampler(obs, actions, log_probs)
        assert sample is not None
        for t in range(T):
            sample(t)
        torch.manual_seed(2)
        want = [policy.sample(torch.from_numpy(obs[t])) for t in range(T)]
        with pytest.raises(IndexError):
            sample(T)
        with pytest.raises(ValueError, match="over_rows takes"):
            policy.rollout_sampler(obs[:, :, :3].copy(), actions, log_probs)
        with pytest.raises(ValueError, match="over_rows takes"):
            policy.rollout_sampler(obs, actions.astype(np.int32), log_probs)
    assert np.array_equal(actions, torch.stack([a for a, _ in want]).numpy())
    assert np.array_equal(log_probs, torch.stack([lp for _, lp in want]).numpy())
    assert len(set(actions.ravel().tolist())) == 3
    assert policy.rollout_sampler(obs, actions, log_probs) is None  # gradients on


def test_sample_with_gradients_or_off_the_kernel_takes_the_tensor_path() -> None:
    policy = ActorCritic(4, ActionSpec("discrete", 2))
    obs = torch.randn(8, 4)
    _, log_probs = policy.sample(obs)  # gradients on: the kernel's outputs would have none
    assert log_probs.requires_grad
    assert ActorCritic(4, ActionSpec("discrete", 2), activation="elu")._sample_kernel() is None
    assert ActorCritic(4, ActionSpec("box", shape=(1,), low=[-1.0], high=[1.0]))._sample_kernel() is None
    with torch.no_grad():
        policy.sample(obs)
    assert policy._sampler
    assert copy.deepcopy(policy)._sampler is None  # copies build their own
    calls = []
    sampler = policy._sampler
    compiled = sampler._fn  # type: ignore[union-attr]
    sampler._fn = lambda *a: calls.append(1) or compiled(*a)  # type: ignore[union-attr]
    with torch.no_grad():
        policy.sample(obs)
        assert calls == [1]
        layer = policy.actor[0]
        layer.weight.data = layer.weight.data.t().contiguous().t()  # same values, not contiguous
        _, log_probs = policy.sample(obs)
    assert not layer.weight.is_contiguous() and calls == [1]  # the tensor path ran, not the kernel
    assert log_probs.shape == (8,)
    policy.double()
    with torch.no_grad():
        _, log_probs = policy.sample(obs.double())  # float64 parameters: the tensor path
    assert log_probs.dtype == torch.float64


@pytest.mark.parametrize(("hidden", "activation"), [((64, 64), "tanh"), ((32,), "relu"), ((16, 24, 8), "tanh")])
def test_kernel_value_equals_the_critic_network(hidden: tuple[int, ...], activation: str) -> None:
    torch.manual_seed(5)
    policy = ActorCritic(4, ActionSpec("discrete", 2), hidden=hidden, activation=activation)
    _randomise(policy)
    obs = 2 * torch.randn(300, 4)
    assert policy._value_kernel() is not None
    with torch.no_grad():
        got = policy.value(obs)
        want = policy.critic(obs).squeeze(-1)  # type: ignore[misc]
    assert got.shape == (300,) and got.grad_fn is None
    assert torch.allclose(got, want, atol=1e-5, rtol=1e-5)
    assert policy.value(obs).requires_grad  # with gradients on, autograd runs through the critic
    with torch.no_grad():
        layer = policy.critic[0]  # type: ignore[index]
        layer.weight.data = layer.weight.data.t().contiguous().t()  # not what the kernel reads
        assert torch.allclose(policy.value(obs), want, atol=1e-5, rtol=1e-5)
    assert copy.deepcopy(policy)._valuer is None  # copies build their own
    with torch.no_grad():
        last = policy.critic[-1]  # type: ignore[index]
        last.bias = torch.nn.Parameter(last.bias + 1.0)  # a new parameter, not new storage
        assert torch.allclose(policy.value(obs), want + 1.0, atol=1e-5, rtol=1e-5)


def test_compiled_gae_equals_the_numpy_reference_to_the_bit() -> None:
    from ascent.returns import gae as reference

    g = torch.Generator().manual_seed(2)
    for T, N in [(1, 1), (5, 8), (32, 3), (200, 1)]:
        rewards, values, next_values = (torch.randn(T, N, generator=g) * 3 for _ in range(3))
        terminated = torch.rand(T, N, generator=g) < 0.1
        truncated = torch.rand(T, N, generator=g) < 0.05
        dones = terminated | truncated
        for gamma, lam in [(0.99, 0.95), (0.98, 0.8), (1.0, 1.0), (0.9, 0.0)]:
            want = reference(rewards, values, next_values, terminated, dones, gamma, lam)
            got = kernels.gae(rewards, values, next_values, terminated, dones, gamma, lam)
            assert got is not None and got.dtype == torch.float32
            assert torch.equal(got, want), (T, N, gamma, lam)
    args = (torch.randn(4, 2, dtype=torch.float64), torch.randn(4, 2, dtype=torch.float64),
            torch.randn(4, 2, dtype=torch.float64), torch.zeros(4, 2, dtype=torch.bool), torch.zeros(4, 2, dtype=torch.bool))
    assert kernels.gae(*args, 0.99, 0.95) is None  # float64: the NumPy reference's job
    strided = torch.randn(2, 4).t()
    assert kernels.gae(strided, strided, strided, args[3], args[4], 0.99, 0.95) is None


A2C_CASES = [  # (hidden, activation, actions, T, N, gamma, lam, vf_coef, ent_coef, normalise)
    ((64, 64), "tanh", 2, 5, 8, 0.99, 1.0, 0.5, 0.0, False),
    ((32,), "relu", 3, 7, 3, 0.98, 0.9, 0.25, 0.01, True),
    ((16, 24, 8), "tanh", 4, 1, 1, 0.9, 0.0, 1.0, 0.05, False),
]


@pytest.mark.parametrize(("hidden", "activation", "n", "T", "N", "gamma", "lam", "vf_coef", "ent_coef", "normalize"),
                         A2C_CASES)
def test_a2c_estimate_and_step_equals_critic_gae_and_autograd(hidden: tuple[int, ...], activation: str, n: int, T: int,
                                                             N: int, gamma: float, lam: float, vf_coef: float,
                                                             ent_coef: float, normalize: bool) -> None:
    """The fused A2C call against the pipeline it replaces, built from independent pieces: V(s)
    from the critic network, GAE from the NumPy reference, the losses by autograd."""
    from ascent.returns import gae as reference_gae

    torch.manual_seed(3)
    policy = ActorCritic(5, ActionSpec("discrete", n), hidden=hidden, activation=activation)
    _randomise(policy)
    g = torch.Generator().manual_seed(4)
    obs = torch.randn(T, N, 5, generator=g)
    next_obs = torch.cat([obs[1:], torch.randn(1, N, 5, generator=g)])
    terminated = torch.rand(T, N, generator=g) < 0.2
    truncated = (torch.rand(T, N, generator=g) < 0.15) & ~terminated
    dones = terminated | truncated
    next_obs[dones] = torch.randn(int(dones.sum()), 5, generator=g)  # an ending step's true final observation
    if T * N == 1:
        dones[0, 0] = terminated[0, 0] = True  # the one-step case still has one episode end
        next_obs[0, 0] = torch.randn(5, generator=g)
    actions = torch.randint(0, n, (T, N), generator=g)
    rewards = torch.randn(T, N, generator=g)

    ref = copy.deepcopy(policy)
    with torch.no_grad():
        values = ref.critic(obs).squeeze(-1)  # type: ignore[misc]
        next_values = ref.critic(next_obs).squeeze(-1)  # type: ignore[misc]
    adv = reference_gae(rewards, values, next_values, terminated, dones, gamma, lam)
    returns = adv + values
    flat_adv = adv.reshape(-1)
    if normalize:
        flat_adv = (flat_adv - flat_adv.mean()) / (flat_adv.std() + 1e-8) if T * N > 1 else flat_adv - flat_adv.mean()
    log_probs, entropy, v = ref.evaluate_actions(obs.reshape(-1, 5), actions.reshape(-1))
    assert v is not None
    pg = policy_gradient_loss(log_probs, flat_adv)
    vf = value_loss(v, returns.reshape(-1))
    (pg + vf_coef * vf - ent_coef * entropy.mean()).backward()
    err = (returns - values).reshape(-1).double()
    explained = 1 - err.var(unbiased=False) / returns.reshape(-1).double().var(unbiased=False)

    opt = adam(policy.stacked_parameters(), lr=1e-3)
    kernel = policy.step_kernel()
    assert kernel is not None
    opt.zero_grad()
    rows = torch.cat([obs.reshape(-1, 5), next_obs[-1], next_obs[dones]])
    metrics, got_values, got_adv, got_returns = kernel.estimate_and_step(
        rows, actions, rewards, terminated, dones, gamma=gamma, lam=lam, vf_coef=vf_coef, ent_coef=ent_coef,
        normalize_advantages=normalize)
    assert torch.allclose(got_values, values.reshape(-1), atol=1e-5)
    assert torch.allclose(got_adv, adv.reshape(-1), atol=1e-4)
    assert torch.allclose(got_returns, returns.reshape(-1), atol=1e-4)
    for p, want in zip(policy.stacked_parameters(), [p.grad for p in ref.stacked_parameters()]):
        assert p.grad is not None and want is not None
        assert torch.allclose(p.grad, want, rtol=1e-4, atol=1e-5 * float(want.abs().max())), p.shape
    want_metrics = [float(pg.detach()), float(vf.detach()), float(entropy.mean().detach()), 0.0, 0.0]
    assert metrics[:5].tolist() == pytest.approx(want_metrics, rel=1e-4, abs=1e-5)
    if T * N > 1:
        assert float(metrics[5]) == pytest.approx(float(explained), rel=1e-4, abs=1e-5)
    with pytest.raises(ValueError, match="bootstrap rows"):
        kernel.estimate_and_step(rows[:-1] if int(dones.sum()) else torch.cat([rows, rows[:1]]), actions, rewards,
                                 terminated, dones, gamma=gamma, lam=lam)
