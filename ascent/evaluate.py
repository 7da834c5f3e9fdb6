"""Evaluating a policy: complete episodes on a fresh batched env, stochastic or deterministic."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import torch

from ascent import rollout
from ascent.envs import make_env
from ascent.errors import AscentError
from ascent.policy import ActorCritic

__all__ = ["evaluate", "run_episodes"]


@torch.no_grad()
def _check_episodes(episodes: Any, verb: str) -> None:
    if not isinstance(episodes, int) or isinstance(episodes, bool) or episodes < 1:
        raise AscentError(f"episodes={episodes!r}: {verb} at least 1 episode")


def run_episodes(
    policy: ActorCritic, env_id: str, episodes: int, *, seed: int = 10_000, deterministic: bool = False,
    num_envs: int | None = None, backend: str = "gymnasium", env_kwargs: dict | None = None, frame_stack: int = 0,
    factory: Any = None,
) -> list[float]:
    """Returns of exactly ``episodes`` episodes: each env's first episode, in rounds of envs.

    Counting only each env's first episode avoids the bias towards short episodes that taking
    whichever episodes finish first would have. ``seed`` seeds the envs and, for sampled
    actions, a random stream of the evaluation's own: the same policy and seed give the same
    returns in any process, and the caller's random state is left as it was. ``factory`` makes the
    env instead of ``env_id`` (one env, or a vector env of its own size)."""
    _check_episodes(episodes, "evaluate")
    device = next(policy.parameters()).device
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        return _returns(policy, env_id, episodes, seed, deterministic, num_envs, backend, env_kwargs, frame_stack,
                        factory)


def _returns(policy: ActorCritic, env_id: str, episodes: int, seed: int, deterministic: bool, num_envs: int | None,
             backend: str, env_kwargs: dict | None, frame_stack: int, factory: Any) -> list[float]:
    env = make_env(env_id, min(num_envs or 32, episodes), backend=backend, env_kwargs=env_kwargs, training=False,
                   action_masks=policy.action.masked, frame_stack=frame_stack, factory=factory)
    per_round = env.num_envs  # (a vector env of the user's has its own)
    returns: list[float] = []
    try:
        obs = env.reset(seed=seed)
        while len(returns) < episodes:
            acc = np.zeros(per_round)
            open_ = np.ones(per_round, dtype=bool)
            open_[: max(per_round - (episodes - len(returns)), 0)] = False  # last round may need fewer
            t = 0
            while open_.any():
                if t == rollout.LONGEST_EPISODE:
                    raise rollout.endless_episode(t, "an evaluation")
                t += 1
                action = policy.act(obs, deterministic=deterministic)
                step = env.step(action)
                acc += step.reward.cpu().numpy()
                done = (step.terminated | step.truncated).cpu().numpy()
                for i in np.flatnonzero(done & open_):
                    returns.append(float(acc[i]))
                open_ &= ~done
                obs = step.obs
            obs = env.reset()
    finally:
        env.close()
    return returns


def evaluate(agent_or_run: Any, episodes: int = 20, deterministic: bool = False, seed: int = 10_000,
             env: Any = None) -> dict[str, Any]:
    """``{"mean_return", "std_return", "episodes", "returns"}`` for a run directory or loaded Agent.
    ``env`` is a factory to evaluate on instead of the run's env id (one that a Python factory made
    and ascent cannot make again by name): a function returning a ``gym.Env``, or a ``VectorEnv``."""
    from ascent.agent import Agent, load

    agent = agent_or_run if isinstance(agent_or_run, Agent) else load(agent_or_run)
    factory = None
    if env is not None:
        if not callable(env):
            raise AscentError(f"env= takes a factory (env=lambda: gym.make(...)), not {type(env).__name__}")
        from ascent.envs.user_vector import probed_factory

        factory = probed_factory(env)[0]
    returns = run_episodes(agent.policy, agent.env_id, episodes, seed=seed, deterministic=deterministic,
                           env_kwargs=agent.config.env_kwargs, frame_stack=agent.config.frame_stack, factory=factory)
    return {
        "env_id": agent.env_id,
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "episodes": len(returns),
        "deterministic": deterministic,
        "returns": returns,
    }


@torch.no_grad()
def record_video(agent_or_run: Any, video_dir: str, episodes: int = 1, deterministic: bool = True,
                 seed: int = 10_000) -> list[str]:
    """MP4s of ``episodes`` episodes with Gymnasium's RecordVideo (the env must render rgb_array).
    ``seed`` seeds the envs and, for sampled actions, a random stream of the recording's own (the
    caller's random state is left as it was), as ``run_episodes`` does."""
    from ascent.agent import Agent, load

    _check_episodes(episodes, "record")
    agent = agent_or_run if isinstance(agent_or_run, Agent) else load(agent_or_run)
    device = next(agent.policy.parameters()).device
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        return _record(agent, video_dir, episodes, deterministic, seed)


def _record(agent: Any, video_dir: str, episodes: int, deterministic: bool, seed: int) -> list[str]:
    import gymnasium as gym
    from gymnasium.wrappers import RecordVideo

    try:
        env = _rendering_env(agent)
    except AscentError:
        raise
    except Exception as e:  # noqa: BLE001 - any env that cannot render is the same user problem
        raise AscentError(f"{agent.env_id} cannot render rgb_array frames ({str(e).splitlines()[0]})") from None
    try:
        env = RecordVideo(_video_frames(env), video_dir, episode_trigger=lambda _: True,
                          name_prefix=_file_safe(agent.env_id))
    except gym.error.DependencyNotInstalled:
        raise AscentError("recording videos needs moviepy: pip install 'ascent[video]'") from None
    with warnings.catch_warnings():
        # the env checker's notes on float frames (which _video_frames converts) and a missing
        # render_fps (RecordVideo then writes 30 frames a second): nothing for the user to do
        warnings.filterwarnings("ignore", message=".*RGB-array rendering should return a numpy array with dtype uint8")
        warnings.filterwarnings("ignore", message=".*No render fps was declared")
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            done, t = False, 0
            while not done:
                if t == rollout.LONGEST_EPISODE:
                    raise rollout.endless_episode(t, "a recording")
                obs, _, term, trunc, _ = env.step(agent.act(obs, deterministic=deterministic))
                done, t = term or trunc, t + 1
        env.close()
    from pathlib import Path

    return sorted(str(p) for p in Path(video_dir).glob("*.mp4"))


def frame_strip(agent_or_run: Any, out: str, frames: int = 6, every: int = 40, seed: int = 10_000) -> str:
    """A PNG of ``frames`` rendered frames, ``every`` steps apart, of one deterministic episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ascent.agent import Agent, load

    agent = agent_or_run if isinstance(agent_or_run, Agent) else load(agent_or_run)
    env = _rendering_env(agent)
    obs, _ = env.reset(seed=seed)
    shots: list[tuple[int, Any]] = []
    t, done = 0, False
    while not done and len(shots) < frames:
        if t % every == 0:
            shots.append((t, env.render()))
        obs, _, term, trunc, _ = env.step(agent.act(obs, deterministic=True))
        done, t = term or trunc, t + 1
    env.close()
    fig, axes = plt.subplots(1, len(shots), figsize=(3 * len(shots), 2.4))
    for ax, (step, img) in zip(np.atleast_1d(axes), shots):
        ax.imshow(img)
        ax.set_title(f"step {step}", fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def video_frame(frame: Any, min_side: int = 160) -> np.ndarray:
    """A rendered frame as a video encoder takes it: uint8 RGB (MinAtar renders floats in [0, 1],
    which a cast alone turns black), and a frame under ``min_side`` pixels scaled up by a whole
    factor, each cell a block (MinAtar's 10 x 10 frames are a dot in a player otherwise)."""
    frame = np.asarray(frame)
    if frame.dtype != np.uint8:
        scale = 255.0 if frame.size and float(frame.max()) <= 1.0 else 1.0
        frame = np.clip(frame * scale, 0, 255).round().astype(np.uint8)
    short = min(frame.shape[:2])
    if 0 < short < min_side:
        k = -(-min_side // short)
        frame = frame.repeat(k, 0).repeat(k, 1)
    return frame


def _video_frames(env: Any) -> Any:
    import gymnasium as gym

    class VideoFrames(gym.Wrapper):
        def render(self) -> Any:
            return video_frame(self.env.render())

    return VideoFrames(env)


def _rendering_env(agent: Any) -> Any:
    """One env of the agent's id rendering rgb_array frames, as evaluation sees it."""
    return agent.make_env(render_mode="rgb_array")


def _file_safe(name: str) -> str:
    """An env id as a file-name prefix: 'corridor:Corridor-v0' -> 'corridor-Corridor-v0'."""
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in name)
