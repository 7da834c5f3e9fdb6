"""Episode ends: same-step autoreset with the true final observation, and truncation bootstrapping."""

import re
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


# --- env_workers: a sync vector env's envs stepped in several processes --------------------------

def _step_both(one, split, steps: int, seed: int | list[int], low: float, high: float) -> int:
    """Step two vector envs with the same actions; every output the same, bit for bit. Returns the
    number of episode ends seen."""
    np.testing.assert_array_equal(one.reset(seed=seed).numpy(), split.reset(seed=seed).numpy())
    rng = np.random.default_rng(0)
    ends = 0
    for _ in range(steps):
        a = torch.from_numpy(rng.uniform(low, high, (one.num_envs, *one.action.shape)).astype(np.float32))
        s1, s2 = one.step(a), split.step(a)
        for field in ("obs", "next_obs", "reward", "terminated", "truncated"):
            np.testing.assert_array_equal(getattr(s1, field).numpy(), getattr(s2, field).numpy(), err_msg=field)
        ends += int((s1.terminated | s1.truncated).sum())
    return ends


@pytest.mark.parametrize("workers", [2, 3, 5])
def test_env_workers_step_the_same_envs_as_one_process(workers):
    # Pendulum's 200-step limit ends episodes inside the rollout (final observations, resets), and
    # actions beyond its bounds are clipped before they reach any process
    one = make_env("Pendulum-v1", 5)
    split = make_env("Pendulum-v1", 5, env_workers=workers)
    try:
        assert len(split._workers) == workers - 1
        assert _step_both(one, split, 230, 11, -3.0, 3.0) == 5
        assert _step_both(one, split, 10, [4, 9, 1, 7, 3], -3.0, 3.0) == 0  # a seed per env
        state = one.get_state()
        assert state is not None and split.get_state() == state  # the exact state, from every process
        split.set_state(one.get_state() | {"steps": 0})
        a = torch.zeros(5, 1)
        np.testing.assert_array_equal(one.step(a).next_obs.numpy(), split.step(a).next_obs.numpy())
    finally:
        one.close()
        split.close()
    assert not any(w.process.is_alive() for w in split._workers) and split._workers == []


def test_env_workers_zero_is_one_per_core_at_most_num_envs():
    from ascent.envs.gym_adapter import cpu_cores

    env = make_env("CartPole-v1", 1, env_workers=0)
    assert env.env_workers == 1 and env._workers == []
    env.close()
    env = make_env("CartPole-v1", 64, env_workers=0)
    assert env.env_workers == min(64, cpu_cores())
    env.close()


def test_a_run_is_the_same_for_any_number_of_env_workers(tmp_path):
    sets = {"env_backend": "gymnasium", "num_envs": 4, "num_steps": 128, "minibatch_size": 128, "epochs": 2,
            "normalize_obs": True, "scale_rewards": True}
    runs = [ascent.train("ppo", "Pendulum-v1", seed=3, steps=2048, out=tmp_path / f"w{w}", progress=False,
                         curves=False, overrides={**sets, "env_workers": w}) for w in (1, 3)]
    from safetensors.torch import load_file

    one, split = (load_file(r.run_dir / "model.safetensors") for r in runs)
    assert one.keys() == split.keys() and all(torch.equal(one[k], split[k]) for k in one)

    def episodes(run):
        lines = (run.run_dir / "episodes.csv").read_text().splitlines()
        return [line.rsplit(",", 1)[0] for line in lines]  # the last column is the wall time

    assert len(episodes(runs[0])) > 5 and episodes(runs[0]) == episodes(runs[1])


class _RaisesFromSeed(gym.Env):
    """Raises at its first step when reset with a seed of 3 or more: env index 3 of a vector env
    seeded with 0, so the error comes from a worker process's shard."""

    observation_space = gym.spaces.Box(-1, 1, (2,), np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.bad = seed >= 3
        return np.zeros(2, np.float32), {}

    def step(self, action):
        if self.bad:
            raise RuntimeError("the simulator lost its connection")
        return np.zeros(2, np.float32), 1.0, False, False, {}


def test_an_env_failing_in_a_worker_process_is_one_line_naming_its_index():
    # shards {0, 1} (the trainer), {2, 3}, {4, 5}: envs 3, 4 and 5 raise, in two workers
    env = make_env("raises-v0", 6, factory=_RaisesFromSeed, env_workers=3)
    try:
        env.reset(seed=0)
        with pytest.raises(AscentError, match=r"raised RuntimeError in step\(\) at step 1 \(env index 3\): the "
                                              r"simulator lost its connection$"):
            env.step(torch.zeros(6, dtype=torch.int64))
        # the other worker's failed step was read too: what comes next is not a stale reply
        assert env.reset(seed=100).shape == (6, 2)
        assert env.get_state() is None  # not a classic-control env
    finally:
        env.close()


def test_a_worker_process_that_dies_is_one_line():
    env = make_env("CartPole-v1", 4, env_workers=2)
    try:
        env.reset(seed=0)
        env._workers[0].process.kill()
        env._workers[0].process.join()
        with pytest.raises(AscentError, match=r"the worker process of env CartPole-v1 \(envs 2-3\) ended \(exit "
                                              r"code -9\); with env_workers=1"):
            env.step(torch.zeros(4, dtype=torch.int64))
    finally:
        env.close()


@pytest.mark.parametrize("sets, words", [
    ({"num_envs": 2, "env_workers": 3}, "env_workers=3 must be between 0 (one per core) and num_envs=2"),
    ({"num_envs": 2, "env_workers": 2, "vector_mode": "async"}, "vector_mode='async' gives every env its own"),
    ({"num_envs": 2, "env_workers": 2, "backend": "ray"}, "with backend='ray' each Ray worker steps its own"),
])
def test_env_workers_that_cannot_be_are_refused(sets, words):
    from ascent.config import make_config

    with pytest.raises(AscentError, match=re.escape(words)):
        make_config("ppo", "Pendulum-v1", sets)


def test_a_run_resumed_with_env_workers_continues_exactly(tmp_path):
    """The workers' envs' state goes into the checkpoint and comes back: a stopped and resumed run
    ends where an uninterrupted one does."""
    from safetensors.torch import load_file

    sets = {"env_backend": "gymnasium", "num_envs": 4, "num_steps": 64, "minibatch_size": 128, "epochs": 1,
            "env_workers": 2}
    whole = ascent.train("ppo", "CartPole-v1", seed=5, steps=1024, out=tmp_path / "whole", progress=False,
                         curves=False, overrides=sets)
    ascent.train("ppo", "CartPole-v1", seed=5, steps=1024, out=tmp_path / "split", progress=False, curves=False,
                 overrides=sets, stop_at_steps=512)
    resumed = ascent.train("ppo", resume=tmp_path / "split", progress=False, curves=False)
    a, b = load_file(whole.run_dir / "model.safetensors"), load_file(resumed.run_dir / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_moments_added_recovers_a_batch_and_shares_merge_to_the_whole():
    # a Ray worker sends back what its steps added to the broadcast moments; the learner merges
    # every worker's share: the result must be the moments of all the rows, as on one machine
    from ascent.networks import RunningNorm, moments_added

    rng = np.random.default_rng(0)
    seen, share_a, share_b = (rng.normal(3.0, 2.0, size=(n, 4)) * [1, 10, 0.1, 1] for n in (500, 37, 64))
    start = RunningNorm((4,))
    start.update(torch.from_numpy(seen))
    broadcast = start.moments()
    shares = []
    for share in (share_a, share_b):
        worker = RunningNorm((4,))
        worker.set_moments(*broadcast)
        for rows in np.array_split(share, 7):  # step by step, as a collector updates
            worker.update(torch.from_numpy(rows))
        added = moments_added(broadcast, worker.moments())
        np.testing.assert_allclose(added[0], share.mean(0), rtol=1e-10)
        np.testing.assert_allclose(added[1], share.var(0), rtol=1e-9)
        assert float(added[2]) == pytest.approx(len(share), rel=1e-12)
        shares.append(added)
    for added in shares:
        start.merge(*added)
    one_machine = RunningNorm((4,))  # its prior (count 1e-4) included
    one_machine.update(torch.from_numpy(np.concatenate([seen, share_a, share_b])))
    for merged, whole in zip(start.moments(), one_machine.moments()):
        np.testing.assert_allclose(merged, whole, rtol=1e-10)
    everything = np.concatenate([seen, share_a, share_b])
    np.testing.assert_allclose(start.mean.numpy(), everything.mean(0), rtol=1e-6)  # the prior's weight
    unchanged = moments_added(broadcast, broadcast)  # a worker that added nothing changes nothing
    start.merge(*unchanged)
    np.testing.assert_allclose(start.mean.numpy(), one_machine.mean.numpy(), rtol=1e-10)


@pytest.mark.parametrize("offset, std, prior", [(0.0, 1.0, 1e2), (1e6, 1e-3, 1e7), (1e3, 10.0, 1e8), (-5e4, 1e2, 1e6)])
def test_merged_shares_match_one_machine_far_from_zero_and_late_in_a_run(offset, std, prior):
    # the share's own moments lose digits to cancellation when the broadcast count dwarfs it, but
    # the merge weighs them by that share of the count: the learner's moments stay one machine's
    from ascent.networks import RunningNorm, moments_added

    rng = np.random.default_rng(1)
    start = (np.full(3, offset + 0.5 * std), np.full(3, 1.3 * std**2), np.array(prior))
    learner, one_machine = RunningNorm((3,)), RunningNorm((3,))
    learner.set_moments(*start)
    one_machine.set_moments(*start)
    for share in (rng.normal(offset, std, size=(1024, 3)) for _ in range(2)):
        worker = RunningNorm((3,))
        worker.set_moments(*start)
        for rows in np.array_split(share, 32):
            worker.update(torch.from_numpy(rows))
            one_machine.update(torch.from_numpy(rows))
        learner.merge(*moments_added(start, worker.moments()))
    (mean, var, count), (mean1, var1, count1) = learner.moments(), one_machine.moments()
    assert np.max(np.abs(mean - mean1)) < 1e-6 * std
    np.testing.assert_allclose(var, var1, rtol=1e-9)
    assert float(count) == float(count1)
