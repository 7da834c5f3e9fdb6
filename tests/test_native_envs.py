"""ascent's native batched CartPole and Pendulum against Gymnasium's, step for step."""

import gymnasium as gym
import numpy as np
import pytest
import torch

from ascent.envs import make_env
from ascent.envs.native import CartPoleTorch, PendulumTorch
from ascent.errors import AscentError


def test_dynamics_equal_gymnasium_from_the_same_states():
    rng = np.random.default_rng(0)
    ref = gym.make("CartPole-v1").unwrapped
    states = rng.uniform(-1, 1, (4000, 4)) * np.array([2.6, 3.0, 0.25, 3.0])
    actions = rng.integers(0, 2, 4000)
    for device_kind in ("numpy", "torch"):
        env = CartPoleTorch(4000)
        s = states if device_kind == "numpy" else torch.from_numpy(states)
        a = actions if device_kind == "numpy" else torch.from_numpy(actions)
        new, reward, term = env.dynamics(s, a)
        assert np.all(np.asarray(reward) == 1.0)
        new = np.asarray(new)
        term = np.asarray(term)
        for i in range(0, 4000, 7):
            ref.state = states[i].copy()
            ref.steps_beyond_terminated = None
            obs, reward, terminated, truncated, _ = ref.step(int(actions[i]))
            np.testing.assert_array_equal(new[i].astype(np.float32), obs)
            np.testing.assert_allclose(new[i], ref.state, rtol=1e-15, atol=1e-15)
            assert bool(term[i]) == terminated and reward == 1.0


def test_compiled_step_equals_gymnasium_bit_for_bit():
    from ascent.kernels import cartpole_step

    assert cartpole_step() is not None  # CPU CartPole steps through the kernel
    rng = np.random.default_rng(1)
    ref = gym.make("CartPole-v1").unwrapped
    states = rng.uniform(-1, 1, (4000, 4)) * np.array([2.6, 3.0, 0.25, 3.0])
    actions = rng.integers(0, 2, 4000)
    env = CartPoleTorch(4000)
    env.reset(seed=0)
    env.state = states.copy()
    step = env.step(torch.from_numpy(actions))
    for i in range(4000):
        ref.state = states[i].copy()
        ref.steps_beyond_terminated = None
        obs, _, terminated, _, _ = ref.step(int(actions[i]))
        np.testing.assert_array_equal(step.next_obs[i].numpy(), obs)
        assert bool(step.terminated[i]) == terminated and not bool(step.truncated[i])
        if not terminated:  # (a terminated env was reset in the same step)
            np.testing.assert_array_equal(env.state[i], ref.state)  # libm's sin and cos, as math's
            np.testing.assert_array_equal(step.obs[i].numpy(), obs)
        else:
            assert float(step.obs[i].abs().max()) <= 0.05
    assert 0 < int(step.terminated.sum()) < 4000
    assert torch.equal(step.reward, torch.ones(4000))


def test_time_limit_and_same_step_autoreset_with_final_observation():
    env = CartPoleTorch(3)
    env.reset(seed=0)
    ref = gym.make("CartPole-v1")  # with its TimeLimit(500)
    ref.reset(seed=0)
    ref.unwrapped.state = env.state[0].copy()
    # Hold the pole up with a simple controller so env 0 reaches the 500-step limit.
    for _ in range(500):
        theta, theta_dot = env.state[:, 2], env.state[:, 3]
        a = torch.from_numpy((theta + 0.5 * theta_dot > 0).astype(np.int64))
        a[1:] = 1  # envs 1 and 2 push right until they fall
        final_before = env.state[0].copy()
        step = env.step(a)
        obs, r, term, trunc, _ = ref.step(int(a[0]))
        assert bool(step.terminated[0]) == term and bool(step.truncated[0]) == trunc
        np.testing.assert_array_equal(step.next_obs[0].numpy(), obs)
        if bool(step.terminated[1]):
            assert float(step.obs[1].abs().max()) <= 0.05  # reset in the same step
            assert float(step.next_obs[1].abs().max()) > 0.05  # the true final observation
    assert trunc and not term
    assert float(step.obs[0].abs().max()) <= 0.05 and env.steps[0] == 0
    assert final_before is not None


def test_native_env_state_round_trip():
    env = CartPoleTorch(5)
    env.reset(seed=1)
    for _ in range(30):
        env.step(torch.randint(0, 2, (5,)))
    saved = env.get_state()
    a = [env.step(torch.ones(5, dtype=torch.long)).obs for _ in range(40)]
    env.set_state(saved)
    b = [env.step(torch.ones(5, dtype=torch.long)).obs for _ in range(40)]
    for x, y in zip(a, b):
        assert torch.equal(x, y)


def test_pendulum_dynamics_equal_gymnasium_from_the_same_states():
    rng = np.random.default_rng(1)
    ref = gym.make("Pendulum-v1").unwrapped
    n = 3000
    states = np.stack([rng.uniform(-12, 12, n), rng.uniform(-9, 9, n)], -1)  # beyond both wraps and clips
    actions = rng.uniform(-3, 3, (n, 1)).astype(np.float32)
    for kind in ("numpy", "torch"):
        env = PendulumTorch(n)
        a = env._actions(torch.from_numpy(actions))
        s = states
        if kind == "torch":
            a, s = torch.as_tensor(a), torch.from_numpy(states)
        new, reward, term = env.dynamics(s, a)
        obs = np.asarray(env.observe(new)).astype(np.float32)
        new, reward = np.asarray(new), np.asarray(reward)
        assert not np.asarray(term).any()
        for i in range(0, n, 7):
            ref.state = states[i].copy()
            want_obs, want_r, terminated, truncated, _ = ref.step(np.clip(actions[i], -2.0, 2.0))
            np.testing.assert_array_equal(obs[i], want_obs)
            np.testing.assert_allclose(new[i], ref.state, rtol=1e-15, atol=1e-14)
            assert np.float32(reward[i]) == np.float32(want_r), (kind, i)
            assert not terminated and not truncated


def test_pendulum_time_limit_autoreset_and_gymnasium_adapter_agree():
    env = make_env("Pendulum-v1", 2, backend="torch")
    ref = gym.make("Pendulum-v1")  # TimeLimit(200)
    env.reset(seed=0)
    ref.reset(seed=0)
    ref.unwrapped.state = env.state[0].copy()
    torque = torch.tensor([[1.5], [-7.0]])  # env 1's torque is clipped to -2
    for _ in range(200):
        step = env.step(torque)
        obs, r, term, trunc, _ = ref.step(np.array([1.5], np.float32))
        np.testing.assert_array_equal(step.next_obs[0].numpy(), obs)
        assert float(step.reward[0]) == np.float32(r)
        assert bool(step.truncated[0]) == trunc and not bool(step.terminated.any())
    assert trunc and env.steps.tolist() == [0, 0]
    assert bool((step.obs[:, 2].abs() <= 1.0).all())  # fresh episodes start with |theta_dot| <= 1
    assert not torch.equal(step.obs, step.next_obs)  # the final observation is kept apart


def test_unknown_native_env_is_a_clear_error():
    with pytest.raises(AscentError, match="no native 'Acrobot-v1'"):
        make_env("Acrobot-v1", 2, backend="torch")


def test_reset_draws_are_numpy_uniform_draw_for_draw():
    for env_cls in (CartPoleTorch, PendulumTorch):
        env = env_cls(7)
        env.reset(seed=4)
        got = env._draw(5)
        want_rng = np.random.default_rng(4)
        high = np.asarray(env_cls.reset_high)
        want_rng.uniform(-high, high, size=(7, env_cls.state_dim))  # the reset's own draw
        assert np.array_equal(got, want_rng.uniform(-high, high, size=(5, env_cls.state_dim)))
