"""Episode ends: same-step autoreset with the true final observation, and truncation bootstrapping."""

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import ascent
from ascent.envs import make_env
from ascent.errors import AscentError
from ascent.policy import ActorCritic
from ascent.rollout import Collector


def test_adapter_matches_single_env_through_time_limits():
    env = make_env("Pendulum-v1", 1)
    ref = gym.make("Pendulum-v1")
    obs = env.reset(seed=5)
    ref_obs, _ = ref.reset(seed=5)
    np.testing.assert_allclose(obs[0].numpy(), ref_obs, rtol=1e-6)
    rng = np.random.default_rng(0)
    truncations = 0
    for _ in range(450):
        a = rng.uniform(-2, 2, size=(1, 1)).astype(np.float32)
        step = env.step(torch.from_numpy(a))
        ref_next, r, term, trunc, _ = ref.step(a[0])
        np.testing.assert_allclose(step.next_obs[0].numpy(), ref_next, rtol=1e-5, atol=1e-6)
        assert bool(step.truncated[0]) == trunc and bool(step.terminated[0]) == term
        if trunc or term:
            truncations += 1
            ref_next, _ = ref.reset()
            assert not np.allclose(step.obs[0].numpy(), step.next_obs[0].numpy())
        np.testing.assert_allclose(step.obs[0].numpy(), ref_next, rtol=1e-5, atol=1e-6)
    assert truncations == 2
    env.close()


def test_rollout_has_no_dummy_steps():
    torch.manual_seed(0)
    env = make_env("CartPole-v1", 4)
    policy = ActorCritic(env.obs_dim, env.action)
    collector = Collector(env, policy, seed=0, gamma=0.99)
    ro = collector.collect(300)
    done = ro.dones
    assert done.sum() >= 10
    # Where no episode ended, the next row acts on exactly the observation that followed.
    same = (ro.obs[1:] == ro.next_obs[:-1]).all(-1)
    assert bool(same[~done[:-1]].all())
    # Where one ended, the next row acts on a fresh reset observation (CartPole resets near 0).
    assert bool((ro.obs[1:][done[:-1]].abs() <= 0.05).all())
    assert bool((ro.next_obs[done].abs().max(-1).values > 0.05).any())  # true final observations kept
    assert sum(length for _, length in ro.episodes) <= 300 * 4
    env.close()


@pytest.mark.parametrize("algo", ["a2c", "ppo"])
def test_critic_learns_discounted_value_of_endless_env(algo, tmp_path):
    # Reward 1 forever, cut at 20 steps by a time limit: V = 1 / (1 - gamma) = 10 only if the
    # truncation bootstraps; treating it as terminal would give about 5.6 on average.
    sets = {"gamma": 0.9, "num_envs": 4, "num_steps": 16, "lr": 3e-3, "ent_coef": 0.0, "optimizer": "adam"}
    if algo == "ppo":
        sets = {**{k: v for k, v in sets.items() if k != "optimizer"}, "minibatch_size": 64, "epochs": 4}
    run = ascent.train(algo, "ascent/Endless-v0", seed=0, steps=25_000, out=tmp_path / "r", overrides=sets,
                       progress=False, target=1e9)
    agent = ascent.load(run.run_dir)
    assert abs(float(agent.value(np.zeros(2, np.float32))) - 10.0) < 0.3


def test_unknown_env_suggests_close_ids():
    with pytest.raises(AscentError, match="did you mean: CartPole-v1"):
        make_env("CartPol-v1", 1)


def test_async_vector_mode_trains(tmp_path):
    run = ascent.train("ppo", "CartPole-v1", seed=0, steps=1024, out=tmp_path / "a", progress=False,
                       overrides={"vector_mode": "async", "num_envs": 2, "num_steps": 256, "minibatch_size": 128,
                                  "epochs": 2})
    assert run.steps == 1024 and (run.run_dir / "model.safetensors").exists()


@pytest.mark.parametrize("numpy_views", [True, False])
def test_episode_tracker_reports_each_finished_episode_and_round_trips(numpy_views):
    from ascent.envs.wrappers import EpisodeTracker

    def make_tracker(n):
        t = EpisodeTracker(n, torch.device("cpu"))
        if not numpy_views:
            t._np = None  # the torch ops CUDA takes
        return t

    g = torch.Generator().manual_seed(0)
    n, steps = 5, 60
    rewards = torch.randn(steps, n, generator=g)
    dones = torch.rand(steps, n, generator=g) < 0.15
    tracker = make_tracker(n)
    got, want = [], []
    ret, length = [0.0] * n, [0] * n
    for t in range(steps):
        if t == 30:  # a resumed tracker continues the episodes in progress
            saved = tracker.state()
            tracker = make_tracker(n)
            tracker.load(saved)
        got.extend(tracker.step(rewards[t], dones[t]))
        for i in range(n):
            ret[i] += float(rewards[t, i])
            length[i] += 1
            if dones[t, i]:
                want.append((ret[i], length[i]))
                ret[i], length[i] = 0.0, 0
    assert len(got) == len(want) > 10
    for (r, n_steps), (wr, wn) in zip(got, want):
        assert n_steps == wn and abs(r - wr) < 1e-9


@pytest.mark.parametrize("env_id", ["CartPole-v1", "Pendulum-v1", "FrozenLake-v1"])
def test_sync_step_equals_gymnasium_sync_vector_env(env_id):
    """The adapter steps the sub-envs itself in sync mode; Gymnasium's SyncVectorEnv in SAME_STEP
    mode from the same seeds and actions gives the same observations, final observations, rewards
    and flags (FrozenLake: Discrete observations, flattened to one-hot)."""
    from gymnasium.vector import AutoresetMode

    n = 5
    env = make_env(env_id, n)
    wrappers = [gym.wrappers.FlattenObservation] if env.flatten_obs else None
    ref = gym.make_vec(env_id, num_envs=n, vectorization_mode="sync",
                       vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP}, wrappers=wrappers)
    obs = env.reset(seed=3)
    ref_obs, _ = ref.reset(seed=3)
    np.testing.assert_array_equal(obs.numpy(), np.asarray(ref_obs, dtype=np.float32).reshape(n, -1))
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(450):
        if env.action.kind == "box":
            a = rng.uniform(-2.5, 2.5, size=(n, 1)).astype(np.float32)
        else:
            a = rng.integers(0, env.action.n, size=n)
        step = env.step(torch.from_numpy(a))
        ref_obs, r, term, trunc, info = ref.step(np.clip(a, -2, 2) if env.action.kind == "box" else a)
        ref_next = np.asarray(ref_obs, dtype=np.float32).reshape(n, -1).copy()
        for i in np.flatnonzero(info.get("_final_obs", np.zeros(n, dtype=bool))):
            ref_next[i] = np.asarray(info["final_obs"][i], dtype=np.float32).reshape(-1)
        np.testing.assert_array_equal(step.obs.numpy(), np.asarray(ref_obs, dtype=np.float32).reshape(n, -1))
        np.testing.assert_array_equal(step.next_obs.numpy(), ref_next)
        np.testing.assert_array_equal(step.reward.numpy(), np.asarray(r, dtype=np.float32))
        np.testing.assert_array_equal(step.terminated.numpy(), term)
        np.testing.assert_array_equal(step.truncated.numpy(), trunc)
        ends += int((term | trunc).sum())
    assert ends > 5
    env.close()
    ref.close()


def _counted(calls: list[str], name: str, method: Callable[..., Any]) -> Callable[..., Any]:
    """``method``, noting ``name`` in ``calls`` each time it runs."""
    return lambda *a: calls.append(name) or method(*a)


@pytest.mark.parametrize(("env_id", "normalize", "num_envs", "backend"), [
    *((env_id, normalize, n, "gymnasium") for env_id, normalize, n in [
        ("CartPole-v1", False, 6), ("FrozenLake-v1", False, 6), ("ascent/Endless-v0", False, 6), ("CartPole-v1", True, 6),
        ("Pendulum-v1", False, 6), ("Pendulum-v1", True, 6), ("CartPole-v1", True, 1), ("Pendulum-v1", True, 1),
        ("Pendulum-v1", True, 2), ("Pendulum-v1", True, 9)]),
    ("CartPole-v1", False, 32, "torch"), ("CartPole-v1", True, 3, "torch")])
def test_numpy_buffer_rollouts_equal_per_step_tensor_rollouts(env_id, normalize, num_envs, backend, monkeypatch):
    """The collector's NumPy-buffer path (Gymnasium sync envs, the compiled sampler) gives the
    rollouts the per-step tensor path gives from the same seeds, field for field and episode for
    episode, through terminations (CartPole, FrozenLake), flattened Discrete observations
    (FrozenLake), truncations (Endless' 20-step limit, Pendulum's 200), Gaussian actions
    (Pendulum), ascent's own compiled CartPole (``backend="torch"``), and observation normalising
    with reward scaling in between (``normalize``), by
    the compiled per-step normalising and scaling, which must then be what ran (the rewards of 8
    or more envs by NumPy's, which sums their returns pairwise)."""
    from ascent.envs.wrappers import RewardScaler
    from ascent.kernels import load
    from ascent.networks import RunningNorm

    if load() is None:
        pytest.skip("no C compiler: the NumPy-buffer path needs the compiled sampler")
    rollouts = {}
    for buffers in (True, False):
        torch.manual_seed(0)
        env = make_env(env_id, num_envs, backend=backend)
        assert env.writes_arrays  # type: ignore[attr-defined]
        env.writes_arrays = buffers  # type: ignore[attr-defined]
        policy = ActorCritic(env.obs_dim, env.action, hidden=(16,), normalize_obs=normalize)
        collector = Collector(env, policy, seed=1, gamma=0.99, scale_rewards=normalize)
        with monkeypatch.context() as m:
            if buffers:  # the per-step path must not run: the comparison would prove nothing
                m.setattr(Collector, "_run", lambda *a, **k: pytest.fail("took the per-step path"))
            numpy_calls: list[str] = []
            counted = buffers and num_envs < 8
            if counted:  # nor the NumPy normalising past the first reset
                m.setattr(RunningNorm, "_update", _counted(numpy_calls, "update", RunningNorm._update))
                m.setattr(RewardScaler, "__call__", _counted(numpy_calls, "scale", RewardScaler.__call__))
            rollouts[buffers] = [collector.collect(k) for k in (1, 37, 64, 64, 64, 200)]
            assert numpy_calls == (["update"] if counted and normalize else []), numpy_calls
        env.close()
    ends = 0
    for fast, slow in zip(rollouts[True], rollouts[False]):
        for name in ("obs", "actions", "log_probs", "rewards", "terminated", "truncated", "next_obs", "valid"):
            assert torch.equal(getattr(fast, name), getattr(slow, name)), name
        assert fast.episodes == slow.episodes and fast.complete and slow.complete
        ends += int(fast.dones.sum())
    if normalize:  # scaled rewards, not the env's own
        last = rollouts[True][-1].rewards
        assert not torch.equal(last, last.round()) and not torch.equal(last, -last.abs().round())
    assert ends > (0 if env_id == "Pendulum-v1" else 10)
    assert any(bool(r.truncated.any()) for r in rollouts[True]) == (env_id in ("ascent/Endless-v0", "Pendulum-v1"))


@pytest.mark.parametrize("env_id", ["user_envs:NaNObs-v0", "user_envs:NaNThenCrash-v0"])
def test_numpy_buffer_rollout_names_the_step_of_a_non_finite_observation(env_id):
    """The buffer path checks finiteness once per rollout; an env that then fails on its
    non-finite state still gets the error naming the step and env, not its own traceback."""
    env = make_env(env_id, 2)
    assert env.writes_arrays  # type: ignore[attr-defined]
    policy = ActorCritic(env.obs_dim, env.action, hidden=(8,))
    collector = Collector(env, policy, seed=0, gamma=0.99)
    collector.collect(3)  # steps 1-3
    with pytest.raises(AscentError, match=r"non-finite observation at step 7, env index 0"):
        collector.collect(6)  # steps 4-9: the check after the rollout (or at the env's failure) names step 7
    env.close()


def test_episode_tracker_rows_equal_steps():
    from ascent.envs.wrappers import EpisodeTracker

    g = torch.Generator().manual_seed(1)
    rewards = torch.randn(40, 3, generator=g).numpy()
    dones = (torch.rand(40, 3, generator=g) < 0.1).numpy()
    dones[10:15] = False  # one chunk without an episode end
    by_rows, by_steps = EpisodeTracker(3, torch.device("cpu")), EpisodeTracker(3, torch.device("cpu"))
    got = []
    for t0 in range(0, 40, 5):  # chunks with and without an episode end
        got.extend(by_rows.step_rows(rewards[t0:t0 + 5], dones[t0:t0 + 5]))
    want = [e for r, d in zip(rewards, dones) for e in by_steps.step_arrays(r, d)]
    assert got == want and len(want) > 3
    assert torch.equal(by_rows.returns, by_steps.returns) and torch.equal(by_rows.lengths, by_steps.lengths)
