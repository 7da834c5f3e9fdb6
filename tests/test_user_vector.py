"""A vector env of the user's own (``env=make_vector_env``, a function returning a
``gymnasium.vector.VectorEnv``) trains as it is: its number of envs, its final observations for
truncation, fresh episodes on resume, and one clear error for what it cannot be."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.vector import AutoresetMode

import ascent
from ascent.envs import make_env
from ascent.envs.user_vector import UserVectorEnv, VectorFactory


def _cartpoles(n: int = 4, mode: AutoresetMode = AutoresetMode.SAME_STEP, **kwargs: object) -> gym.vector.VectorEnv:
    return gym.make_vec("CartPole-v1", num_envs=n, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": mode}, **kwargs)


def test_ppo_solves_cartpole_on_a_users_vector_env(tmp_path: Path) -> None:
    run = ascent.train("ppo", env=_cartpoles, steps=32768, seed=0, out=tmp_path / "r", progress=False, preset=None)
    assert run.steps == 32768 and (tmp_path / "r" / "config.toml").read_text().count("num_envs = 4") == 1
    assert ascent.evaluate(run.run_dir, episodes=10, deterministic=True)["mean_return"] >= 400


def test_a_truncated_episode_bootstraps_from_its_final_observation() -> None:
    """At a time limit the step's ``next_obs`` is the episode's last observation (the vector env's
    ``final_obs``), the same one a single env stepped with the same actions reaches, and ``obs`` is
    the next episode's first."""
    env = UserVectorEnv(_cartpoles(2, max_episode_steps=5), "CartPole-v1")
    single = gym.make("CartPole-v1", max_episode_steps=5)
    try:
        assert env.num_envs == 2 and env.obs_dim == 4 and env.get_state() is None
        first = env.reset(seed=7)
        want, _ = single.reset(seed=7)
        assert torch.equal(first[0], torch.as_tensor(want))
        for t in range(5):
            step = env.step(torch.tensor([t % 2, 0]))
            want, _, terminated, truncated, _ = single.step(t % 2)
        assert bool(step.truncated[0]) and not bool(step.terminated[0]) and truncated and not terminated
        assert torch.equal(step.next_obs[0], torch.as_tensor(want))
        assert not torch.equal(step.obs[0], step.next_obs[0])  # autoreset in the same step
    finally:
        env.close()
        single.close()


@pytest.mark.parametrize("env_id", ["ascent/DictCue-v0", "ascent/CameraCue-v0"])
def test_a_users_vector_env_of_dict_observations_is_flattened_as_ascents_own(env_id: str, tmp_path: Path) -> None:
    """Row by row as ascent's own envs flatten them (a Dict's image first, for the CNN), the final
    observation of an ending episode too; and it learns."""
    def make() -> gym.vector.VectorEnv:
        return gym.make_vec(env_id, num_envs=4, vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP})

    theirs, ours = UserVectorEnv(make(), env_id), make_env(env_id, 4)
    try:
        assert (theirs.obs_dim, theirs.image) == (ours.obs_dim, ours.image)
        assert torch.equal(theirs.reset(seed=3), ours.reset(seed=3))
        a, b = theirs.step(torch.ones(4, dtype=torch.long)), ours.step(torch.ones(4, dtype=torch.long))
        assert bool(a.terminated.all()) and torch.equal(a.next_obs, b.next_obs) and torch.equal(a.obs, b.obs)
    finally:
        theirs.close()
        ours.close()
    run = ascent.train("ppo", env=make, steps=4096, seed=0, out=tmp_path / "r", progress=False,
                       overrides={"num_steps": 32, "minibatch_size": 64, "lr": 1e-3})
    assert ascent.evaluate(run.run_dir, episodes=100, seed=5)["mean_return"] >= 0.9


def test_a_run_on_an_unregistered_vector_env_says_how_to_evaluate_it(tmp_path: Path) -> None:
    def mine() -> gym.vector.VectorEnv:  # no spec: the run records it as factory:mine
        return gym.vector.SyncVectorEnv([lambda: gym.make("CartPole-v1")] * 2, autoreset_mode=AutoresetMode.SAME_STEP)

    run = ascent.train("ppo", env=mine, steps=1024, out=tmp_path / "r", progress=False, preset=None,
                       overrides={"num_steps": 256})
    with pytest.raises(ascent.AscentError, match=r"factory:.*mine was made by a Python factory.*gymnasium.register"):
        ascent.evaluate(run.run_dir, episodes=2)
    agent = ascent.load(run.run_dir)  # the policy itself loads, and acts on the user's own env
    assert agent.act(np.zeros(4, np.float32)) in (0, 1)
    # evaluated on the factory itself: a vector env's own number of envs, or one env's copies
    on_vector = ascent.evaluate(run.run_dir, episodes=5, env=mine, deterministic=True)
    on_single = ascent.evaluate(run.run_dir, episodes=5, env=lambda: gym.make("CartPole-v1"), deterministic=True)
    assert on_vector["episodes"] == on_single["episodes"] == 5
    with pytest.raises(ascent.AscentError, match="env= takes a factory"):
        ascent.evaluate(run.run_dir, episodes=2, env=gym.make("CartPole-v1"))


def test_a_resumed_run_on_a_users_vector_env_starts_fresh_episodes(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                                                    ) -> None:
    kw = {"seed": 1, "steps": 8192, "progress": False, "preset": None, "overrides": {"num_steps": 512}}
    ascent.train("ppo", env=_cartpoles, out=tmp_path / "r", stop_at_steps=4096, **kw)  # type: ignore[arg-type]
    resumed = ascent.train("ppo", env=_cartpoles, resume=tmp_path / "r", progress=False)
    assert resumed.steps == 8192
    assert "cannot be copied" in capsys.readouterr().err


@pytest.mark.parametrize(("make", "sets", "words"), [
    (lambda: _cartpoles(mode=AutoresetMode.NEXT_STEP), {}, "autoresets in NEXT_STEP mode; .*SAME_STEP"),
    (_cartpoles, {"num_envs": 8}, "num_envs=8: the factory makes its own vector env of 4 envs"),
    (_cartpoles, {"vector_mode": "async"}, "vector_mode='async': the factory makes its own vector env"),
])
def test_what_a_users_vector_env_cannot_be_is_one_clear_error(make, sets: dict, words: str, tmp_path: Path) -> None:
    with pytest.raises(ascent.AscentError, match=words):
        ascent.train("ppo", env=make, steps=256, out=tmp_path / "r", progress=False, preset=None, overrides=sets)
    assert not (tmp_path / "r").exists()
    with pytest.raises(ascent.AscentError, match="frame_stack=2: these shape the vector envs ascent makes"):
        make_env("CartPole-v1", 4, factory=VectorFactory(_cartpoles, 4), frame_stack=2)
