"""Frame stacking (``frame_stack = N``) for an env whose one observation does not show the whole
state: the policy sees the last N observations, oldest first (images along their channels); the stack starts again at every
episode inside the vector env; evaluation, the agent and its env stack them as training did."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

import ascent
from ascent.envs import make_env
from ascent.errors import AscentError

SETS = {"num_envs": 4, "num_steps": 128}


def test_a_stack_of_two_solves_what_one_observation_cannot(tmp_path: Path) -> None:
    one = ascent.train("ppo", "ascent/Recall-v0", steps=8192, seed=0, out=tmp_path / "one", progress=False,
                       overrides=SETS)
    two = ascent.train("ppo", "ascent/Recall-v0", steps=8192, seed=0, out=tmp_path / "two", progress=False,
                       overrides={**SETS, "frame_stack": 2})
    # the cue is gone when it must be named: a third by chance, all of it with the step before in view
    assert ascent.evaluate(one.run_dir, episodes=30, deterministic=True)["mean_return"] < 0.6
    assert ascent.evaluate(two.run_dir, episodes=30, deterministic=True)["mean_return"] == 1.0
    agent = ascent.load(two.run_dir)
    env = agent.make_env()
    obs, _ = env.reset(seed=4)
    cue = int(np.argmax(obs[-1][:3]))
    obs, *_ = env.step(agent.act(obs, deterministic=True))
    obs, reward, terminated, *_ = env.step(agent.act(obs, deterministic=True))
    assert terminated and reward == 1.0, cue
    with pytest.raises(AscentError, match="stacked observations, which hold their masks"):
        agent.act(obs, action_mask=np.ones(3))


def test_the_stack_starts_again_at_every_episode_inside_the_vector_env() -> None:
    env = make_env("ascent/Recall-v0", 2, frame_stack=2)
    try:
        assert env.obs_dim == 8
        first = env.reset(seed=0)
        cue = first[:, 4:]
        assert torch.equal(first[:, :4], cue)  # a reset's observation fills the stack
        step = env.step(torch.zeros(2, dtype=torch.long))
        gone = torch.tensor([0.0, 0.0, 0.0, 1.0])
        assert torch.equal(step.obs[:, :4], cue) and (step.obs[:, 4:] == gone).all()
        step = env.step(torch.zeros(2, dtype=torch.long))
        assert step.terminated.all()
        assert (step.next_obs == torch.cat([gone, gone])).all()  # the episode's last stack
        fresh = step.obs  # the next episode's first: its own cue twice, nothing of the last one
        assert torch.equal(fresh[:, :4], fresh[:, 4:]) and (fresh[:, 3] == 0).all()
    finally:
        env.close()


def test_masks_stay_the_last_columns_of_a_stack(tmp_path: Path) -> None:
    run = ascent.train("ppo", "ascent/MaskedPick-v0", steps=8192, seed=0, out=tmp_path / "r", progress=False,
                       overrides={**SETS, "frame_stack": 2})
    agent = ascent.load(run.run_dir)
    assert agent.policy.obs_dim == 2 * (2 + 6) and agent.policy.mask_width == 6
    assert ascent.evaluate(run.run_dir, episodes=20, deterministic=True)["mean_return"] == 8.0
    env = agent.make_env()
    obs, info = env.reset(seed=0)
    assert obs.shape == (2, 8) and obs[-1][-6:].tolist() == info["action_mask"].tolist()


@pytest.mark.parametrize("layout", ["HWC", "CHW", "HW"])
def test_images_stack_along_their_channels_oldest_first(layout: str) -> None:
    env = make_env("ascent/Recall-v0", 2, frame_stack=2, env_kwargs={"pixels": layout})
    try:
        want = {"HWC": [9, 9, 2], "CHW": [2, 9, 9], "HW": [9, 9, 2]}[layout]
        assert env.image is not None and env.image["shape"] == want and env.obs_dim == 162
        assert env.image["layout"] == ("CHW" if layout == "CHW" else "HWC")  # (2, 9, 9) is not read as H x W x C

        def frames(obs: torch.Tensor) -> torch.Tensor:  # (envs, frame, 9, 9), oldest frame first
            x = obs.reshape(-1, *want)
            return x if layout == "CHW" else x.permute(0, 3, 1, 2)

        first = frames(env.reset(seed=1))
        cue = torch.zeros(2, 9, 9)
        for i, c in enumerate(first[:, 0, 0].argmax(-1).div(3, rounding_mode="floor").tolist()):
            cue[i, :, 3 * c:3 * c + 3] = 255
        assert torch.equal(first, torch.stack([cue, cue], 1))  # a reset's frame fills the stack
        step = env.step(torch.zeros(2, dtype=torch.long))
        assert torch.equal(frames(step.obs), torch.stack([cue, torch.zeros_like(cue)], 1))
    finally:
        env.close()


def test_a_stack_of_two_frames_solves_the_pixel_recall(tmp_path: Path) -> None:
    sets = {**SETS, "frame_stack": 2, "env_kwargs": {"pixels": "CHW"}}
    run = ascent.train("ppo", "ascent/Recall-v0", steps=8192, seed=0, out=tmp_path / "r", progress=False,
                       overrides=sets)
    assert ascent.evaluate(run.run_dir, episodes=30, deterministic=True)["mean_return"] == 1.0
    agent = ascent.load(run.run_dir)
    env = agent.make_env()
    obs, _ = env.reset(seed=4)
    assert obs.shape == (2, 9, 9)  # the frames along C x H x W's channels, as training stacked them
    cue = int(obs[0, 0].argmax()) // 3
    obs, *_ = env.step(agent.act(obs, deterministic=True))
    obs, reward, terminated, *_ = env.step(agent.act(obs, deterministic=True))
    assert terminated and reward == 1.0, cue
    minatar = make_env("MinAtar/Breakout-v1", 1, frame_stack=3)  # bool planes stack as pixels do
    try:
        assert minatar.image is not None and minatar.image["shape"] == [10, 10, 12]
    finally:
        minatar.close()


@pytest.mark.parametrize("mask_in", ["info", "method"])
def test_an_image_stack_keeps_the_newest_mask_after_the_stacked_pixels(mask_in: str, tmp_path: Path) -> None:
    kw = {"pixels": True, "mask_in": mask_in}
    env = make_env("ascent/MaskedPick-v0", 2, env_kwargs=kw, frame_stack=3)
    try:
        assert env.obs_dim == 3 * 100 + 6 and env.image is not None and env.image["shape"] == [10, 10, 3]
        first = env.reset(seed=0)
        step = env.step(torch.zeros(2, dtype=torch.long) + first[:, -6:].argmax(1))  # an allowed action each
        pixels = step.obs[:, :300].reshape(2, 10, 10, 3)
        assert torch.equal(pixels[..., 1], first[:, :300].reshape(2, 10, 10, 3)[..., 2])  # the frames shift by one
    finally:
        env.close()
    run = ascent.train("ppo", "ascent/MaskedPick-v0", steps=4096, seed=0, out=tmp_path / "r", progress=False,
                       env_kwargs=kw, overrides={**SETS, "frame_stack": 3})
    assert ascent.evaluate(run.run_dir, episodes=10, deterministic=True)["mean_return"] >= 7.0  # uniform: ~2.6
    agent = ascent.load(run.run_dir)
    played = agent.make_env()
    obs, info = played.reset(seed=1)
    mask = info["action_mask"] if mask_in == "info" else played.get_wrapper_attr("action_masks")()
    assert obs.shape == (306,) and obs[-6:].tolist() == np.asarray(mask, dtype=np.float32).tolist()
    assert mask[agent.act(obs, deterministic=True)] == 1


@pytest.mark.parametrize(("env_id", "sets", "words"), [
    ("ALE/Pong-v5", {}, "ALE/Pong-v5's Atari preprocessing stacks 4 frames already; set frame_stack=0"),
    ("ascent/MaskedPick-v0", {"env_kwargs": {"pixels": True, "mask_in": "observation"}},
     "comes in a Dict beside its action mask, which ascent does not stack"),
    ("CartPole-v1", {"env_backend": "torch"}, "needs env_backend='gymnasium'"),
])
def test_a_stack_that_cannot_apply_is_one_clear_error(env_id: str, sets: dict, words: str, tmp_path: Path) -> None:
    with pytest.raises(AscentError, match=words.replace("(", r"\(").replace(")", r"\)")):
        ascent.train("ppo", env_id, steps=256, out=tmp_path / "r", progress=False, overrides={"frame_stack": 4, **sets})
    assert not (tmp_path / "r").exists()
    with pytest.raises(AscentError, match="frame_stack=-1 must be 0"):
        ascent.train("ppo", "CartPole-v1", steps=256, out=tmp_path / "r", progress=False, overrides={"frame_stack": -1})
