"""The compiled library's inference-side kernels (the collector's sampler, the critic's forward, GAE)
equal the tensor code, and the library is built and cached safely. The compiled loss gradients are
held to autograd of the algorithms' loss() in test_accel.py."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest
import torch

import ascent.kernels as kernels
from ascent.distributions import (
    ActionSpec,
    masked_logits,
    sample_bernoulli,
    sample_categorical,
    sample_gaussian,
    sample_multi_categorical,
)
from ascent.policy import ActorCritic


def _randomise(policy: ActorCritic) -> None:
    """Every weight and bias away from its initial value (zero biases, a tiny actor output layer)."""
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.3 * torch.randn_like(p))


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


@pytest.mark.parametrize(("nvec", "masked"), [((2, 3), False), ((3, 2, 4), False), ((3, 3), True)])
def test_kernel_sample_draws_what_sample_multi_categorical_draws(nvec: tuple[int, ...], masked: bool) -> None:
    """A MultiDiscrete actor's compiled sample: each part's action picked by the uniforms one
    torch.rand per part draws, the log-prob the sum over parts; a masked part never picks a masked
    action."""
    torch.manual_seed(4)
    width = sum(nvec)
    policy = ActorCritic(4 + width * masked, ActionSpec("multi_discrete", nvec=nvec, masked=masked), hidden=(32, 32))
    _randomise(policy)
    with torch.no_grad():
        policy.actor[-1].weight.mul_(10)
    assert policy._sample_kernel() is not None
    obs = torch.randn(500, policy.obs_dim)
    if masked:  # each part allows a random half of its actions, at least its first
        obs[:, 4:] = (torch.rand(500, width) < 0.5).float()
        for off in (0, 3):
            obs[:, 4 + off] = 1.0
    with torch.no_grad():
        torch.manual_seed(11)
        actions, log_probs = policy.sample(obs)
        torch.manual_seed(11)
        logits = policy.actor(obs)
        if masked:
            logits = masked_logits(logits, obs[:, 4:])
        want_actions, want_log_probs = sample_multi_categorical(logits, nvec)
    assert actions.shape == (500, len(nvec)) and torch.equal(actions, want_actions)
    assert torch.allclose(log_probs, want_log_probs, atol=1e-5)
    for k in range(len(nvec)):
        assert len(set(actions[:, k].tolist())) > 1
    if masked:
        chosen = obs[:, 4:].gather(1, actions + torch.tensor([0, 3]))
        assert (chosen == 1.0).all()


@pytest.mark.parametrize(("hidden", "activation", "dim"), [((64, 64), "tanh", 3), ((32,), "relu", 1)])
def test_kernel_sample_draws_what_sample_gaussian_draws(hidden: tuple[int, ...], activation: str, dim: int) -> None:
    torch.manual_seed(4)
    spec = ActionSpec("box", shape=(dim,), low=[-1.0] * dim, high=[1.0] * dim)
    policy = ActorCritic(5, spec, hidden=hidden, activation=activation, log_std_init=-0.7)
    _randomise(policy)
    assert policy._sample_kernel() is not None
    obs = torch.randn(300, 5)
    with torch.no_grad():
        torch.manual_seed(12)
        actions, log_probs = policy.sample(obs)
        torch.manual_seed(12)
        want_actions, want_log_probs = sample_gaussian(policy.actor(obs), policy.head.log_std)
        exact = policy.dist(obs).log_prob(actions)
    assert actions.shape == (300, dim) and log_probs.shape == (300,)
    assert torch.allclose(actions, want_actions, atol=1e-5)  # the same noise gives the same actions
    assert torch.allclose(log_probs, want_log_probs, atol=1e-5)
    assert torch.allclose(log_probs, exact, atol=1e-4)  # and the log-prob is the distribution's


def _drawn_both_ways(policy: ActorCritic, T: int, N: int, actions: Any, per_step: Any) -> tuple[Any, ...]:
    """(obs, the rollout sampler, its log-probs, the actions and log-probs of ``per_step(obs[t])``
    for each t): the rollout sampler's draws written into ``actions``, both from one generator state."""
    obs = torch.randn(T + 1, N, policy.obs_dim).numpy()
    log_probs = np.zeros((T, N), dtype=np.float32)
    with torch.no_grad():
        torch.manual_seed(2)
        sample = policy.rollout_sampler(obs, actions, log_probs)
        assert sample is not None
        for t in range(T):
            sample(t)
        torch.manual_seed(2)
        want = [per_step(torch.from_numpy(obs[t])) for t in range(T)]
    return (obs, sample, log_probs, torch.stack([a for a, _ in want]).numpy(),
            torch.stack([lp for _, lp in want]).numpy())


def test_gaussian_rollout_sampler_draws_what_per_step_samples_draw() -> None:
    torch.manual_seed(6)
    spec = ActionSpec("box", shape=(2,), low=[-1.0] * 2, high=[1.0] * 2)
    policy = ActorCritic(3, spec, hidden=(16,))
    _randomise(policy)
    actions = np.zeros((6, 4, 2), dtype=np.float32)
    obs, _, log_probs, want_actions, want_log_probs = _drawn_both_ways(policy, 6, 4, actions, policy.sample)
    with torch.no_grad(), pytest.raises(ValueError, match="over_rows takes"):
        policy.rollout_sampler(obs, actions[..., :1].copy(), log_probs)
    assert np.array_equal(actions, want_actions)
    assert np.array_equal(log_probs, want_log_probs)


def test_rollout_sampler_draws_what_per_step_samples_draw() -> None:
    """``rollout_sampler`` (one torch.rand for the T steps, rows written in place) picks the
    actions and log-probs T calls of ``sample`` pick from the same generator state, bit for bit;
    bad buffers and rows out of range are refused, and it is None with gradients on."""
    torch.manual_seed(5)
    policy = ActorCritic(4, ActionSpec("discrete", 3), hidden=(16, 16))
    _randomise(policy)
    T, N = 7, 5
    actions = np.zeros((T, N), dtype=np.int64)
    obs, sample, log_probs, want_actions, want_log_probs = _drawn_both_ways(policy, T, N, actions, policy.sample)
    with torch.no_grad():
        with pytest.raises(IndexError):
            sample(T)
        with pytest.raises(ValueError, match="over_rows takes"):
            policy.rollout_sampler(obs[:, :, :3].copy(), actions, log_probs)
        with pytest.raises(ValueError, match="over_rows takes"):
            policy.rollout_sampler(obs, actions.astype(np.int32), log_probs)
    assert np.array_equal(actions, want_actions)
    assert np.array_equal(log_probs, want_log_probs)
    assert len(set(actions.ravel().tolist())) == 3
    assert policy.rollout_sampler(obs, actions, log_probs) is None  # gradients on


@pytest.mark.parametrize("bits", [1, 5])
def test_kernel_sample_draws_what_sample_bernoulli_draws(bits: int) -> None:
    torch.manual_seed(8)
    policy = ActorCritic(3, ActionSpec("multi_binary", bits), hidden=(32,))
    _randomise(policy)
    with torch.no_grad():
        policy.actor[-1].weight.mul_(5)
    assert policy._sample_kernel() is not None
    obs = torch.randn(400, 3)
    with torch.no_grad():
        torch.manual_seed(12)
        actions, log_probs = policy.sample(obs)
        torch.manual_seed(12)
        want_actions, want_log_probs = sample_bernoulli(policy.actor(obs))
    assert actions.shape == (400, bits) and torch.equal(actions, want_actions)
    assert torch.allclose(log_probs, want_log_probs, atol=1e-5)
    assert 0 < float(actions.mean()) < 1
    actions_buffer = np.zeros((6, 5, bits), dtype=np.float32)
    _, _, buffered_log_probs, want_rows, want_row_log_probs = _drawn_both_ways(policy, 6, 5, actions_buffer,
                                                                               policy.sample)
    assert np.array_equal(actions_buffer, want_rows) and np.array_equal(buffered_log_probs, want_row_log_probs)


def test_multi_discrete_rollout_sampler_draws_what_per_step_samples_draw() -> None:
    """The same for a MultiDiscrete actor: actions [T, N, parts], and the per-step samples of the
    tensor head (off the kernel) pick the same actions from the same generator state."""
    torch.manual_seed(6)
    policy = ActorCritic(4, ActionSpec("multi_discrete", nvec=(3, 2, 4)), hidden=(16,))
    _randomise(policy)
    actions = np.zeros((6, 5, 3), dtype=np.int64)
    obs, _, log_probs, want_actions, want_log_probs = _drawn_both_ways(
        policy, 6, 5, actions, lambda o: policy.head.sample(policy.actor(o)))
    with torch.no_grad(), pytest.raises(ValueError, match=r"actions \[T, N, 3\]"):
        policy.rollout_sampler(obs, actions[..., 0].copy(), log_probs)
    assert np.array_equal(actions, want_actions)
    assert np.allclose(log_probs, want_log_probs, atol=1e-5)


def test_sample_with_gradients_or_off_the_kernel_takes_the_tensor_path() -> None:
    policy = ActorCritic(4, ActionSpec("discrete", 2))
    obs = torch.randn(8, 4)
    _, log_probs = policy.sample(obs)  # gradients on: the kernel's outputs would have none
    assert log_probs.requires_grad
    assert ActorCritic(4, ActionSpec("discrete", 2), activation="elu")._sample_kernel() is None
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


@pytest.mark.parametrize(("n", "d", "passthrough"), [(1, 11, 0), (2, 11, 0), (5, 27, 0), (16, 17, 0), (64, 3, 0),
                                                    (1, 11, 6), (4, 9, 9), (16, 17, 5)])
def test_compiled_observation_normalising_equals_running_norm_to_the_bit(n: int, d: int, passthrough: int) -> None:
    """The collector's compiled normalising for n env rows: the same running moments (updated in
    place) and the same normalised rows as ``RunningNorm.update`` then ``normalize``, bit for bit,
    over steps whose values span orders of magnitude (so a changed summation order would show).
    The last ``passthrough`` columns (an action mask's 0s and 1s) come out as they went in."""

    from ascent.networks import RunningNorm

    if kernels.load() is None:
        pytest.skip("no C compiler")
    rng = np.random.default_rng(n * 100 + d)
    steps = 40
    raw = (rng.standard_normal((steps + 1, n, d)) * 10.0 ** rng.uniform(-8, 8, (steps + 1, n, d))).astype(np.float32)
    if passthrough:
        raw[..., d - passthrough:] = rng.integers(0, 2, (steps + 1, n, passthrough))
    compiled = RunningNorm((d,), clip=5.0, passthrough=passthrough)
    reference = RunningNorm((d,), clip=5.0, passthrough=passthrough)
    raw_obs = np.empty((n, d), dtype=np.float32)
    raw_next = np.ascontiguousarray(raw[1:])
    obs = np.empty((steps + 1, n, d), dtype=np.float32)
    next_obs = np.empty((steps, n, d), dtype=np.float32)
    moments = compiled.numpy_moments()
    assert moments is not None
    step = kernels.obs_norm_stepper(moments, compiled.clip, raw_obs, raw_next, obs, next_obs, passthrough=passthrough)
    assert step is not None
    for t in range(steps):
        raw_obs[...] = raw[t]
        step(t)
        reference.update(torch.from_numpy(raw[t].copy()))
        assert np.array_equal(obs[t + 1], reference.normalize(torch.from_numpy(raw[t].copy())).numpy())
        assert np.array_equal(next_obs[t], reference.normalize(torch.from_numpy(raw[t + 1].copy())).numpy())
        assert np.array_equal(obs[t + 1][:, d - passthrough:], raw[t][:, d - passthrough:])
    for name in ("mean", "var", "count"):
        assert torch.equal(getattr(compiled, name), getattr(reference, name)), name


@pytest.mark.parametrize("n", [1, 2, 7])
def test_compiled_reward_scaling_equals_the_reward_scaler_to_the_bit(n: int) -> None:
    """The compiled reward scaling for 1 to 7 envs (episodes ending at random) gives the scaled
    rewards, returns and running moments ``RewardScaler`` gives, bit for bit; 8 or more envs are
    left to the scaler itself (NumPy sums 8 or more returns pairwise)."""

    from ascent.envs.wrappers import RewardScaler

    if kernels.load() is None:
        pytest.skip("no C compiler")
    rng = np.random.default_rng(n)
    steps = 60
    raw = (rng.standard_normal((steps, n)) * 10.0 ** rng.uniform(-2, 2, (steps, n))).astype(np.float32)
    terminated, truncated = rng.random((steps, n)) < 0.05, rng.random((steps, n)) < 0.03
    compiled, reference = RewardScaler(n, 0.99, torch.device("cpu")), RewardScaler(n, 0.99, torch.device("cpu"))
    state = compiled.numpy_state()
    assert state is not None
    out = np.empty((steps, n), dtype=np.float32)
    step = kernels.reward_scale_stepper(state[0], state[1], 0.99, compiled.clip, raw, terminated, truncated, out)
    assert step is not None
    for t in range(steps):
        step(t)
        expected = reference(torch.from_numpy(raw[t].copy()), torch.from_numpy(terminated[t] | truncated[t]))
        assert np.array_equal(out[t], expected.numpy())
    assert torch.equal(compiled.ret, reference.ret)
    for name in ("mean", "var", "count"):
        assert torch.equal(getattr(compiled.norm, name), getattr(reference.norm, name)), name
    eight = RewardScaler(8, 0.99, torch.device("cpu"))
    eight_state = eight.numpy_state()
    assert eight_state is not None
    assert kernels.reward_scale_stepper(eight_state[0], eight_state[1], 0.99, 10.0, np.zeros((1, 8), np.float32),
                                        np.zeros((1, 8), bool), np.zeros((1, 8), bool),
                                        np.zeros((1, 8), np.float32)) is None
