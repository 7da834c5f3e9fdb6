"""PPO training throughput on an Atari game, ascent against Stable-Baselines3 at identical settings.

    pip install -e ".[bench]"
    python benchmarks/atari_throughput.py --env ALE/Pong-v5 --steps 8192 --repeats 2

Both sides get rl-baselines3-zoo's Atari PPO settings: 8 envs in subprocesses, 128 steps, 4 epochs
of 256-sample minibatches, lr 2.5e-4 and clip 0.1 both annealed, entropy 0.01, value 0.5, one
Nature CNN shared by actor and critic; the same preprocessing (no-op starts, frame skip 4 with
max-pooling, 84x84 grey, life-loss terminal and reward clipping for training, 4-frame stack) on
the same ALE env (``frameskip=1`` underneath, the v5 sticky actions on both). ascent's number is
its whole ``ascent.train()`` (its shipped ``ppo-atari`` preset: one torch thread while the envs step,
every core for the update, ``update_threads = -1``), SB3's its ``learn()``, timed both at one torch
thread and at torch's default (every core, what an SB3 user gets): the Nature CNN is large enough
that a second thread speeds its update, so one thread alone would handicap SB3. The ratio is
against the faster of SB3's two. Order rotates per repeat. Also reported: the preprocessed envs
alone, 8 in subprocesses, random actions. The table is appended to
benchmarks/results/atari_throughput.md.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from host import describe as describe_host
from throughput import ascent_rate, sb3_rate

from ascent.envs import atari

TORCH_DEFAULT_THREADS = torch.get_num_threads()  # before main() sets one


def _lin(v: float):  # type: ignore[no-untyped-def]
    return lambda remaining: remaining * v


def env_only(env_id: str, steps: int) -> float:
    vec = gym.vector.AsyncVectorEnv([lambda: atari.make(env_id, True)] * 8)
    vec.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps // 8):
        vec.step(np.random.randint(0, vec.single_action_space.n, 8))  # type: ignore[attr-defined]
    rate = (steps // 8) * 8 / (time.perf_counter() - start)
    vec.close()
    return rate


def run_ascent(env_id: str, steps: int, seed: int) -> float:
    return ascent_rate("ppo", env_id, steps, seed=seed)


def run_sb3(env_id: str, steps: int, seed: int, threads: int = 1) -> float:
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _sb3(env_id, steps, seed)
    finally:
        torch.set_num_threads(before)


def _sb3(env_id: str, steps: int, seed: int) -> float:
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_atari_env
    from stable_baselines3.common.vec_env import SubprocVecEnv, VecFrameStack

    def make_game(**kwargs):  # type: ignore[no-untyped-def]  # in SB3's subprocesses, which import nothing
        import ale_py

        gym.register_envs(ale_py)
        return gym.make(env_id, **kwargs)

    venv = VecFrameStack(make_atari_env(make_game, n_envs=8, seed=seed, vec_env_cls=SubprocVecEnv,
                                        env_kwargs={"frameskip": 1}), n_stack=4)
    model = PPO("CnnPolicy", venv, n_steps=128, n_epochs=4, batch_size=256, learning_rate=_lin(2.5e-4),
                clip_range=_lin(0.1), vf_coef=0.5, ent_coef=0.01, seed=seed, verbose=0, device="cpu")
    return sb3_rate(model, steps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="ALE/Pong-v5")
    ap.add_argument("--steps", type=int, default=8192)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--note", default="", help="what else ran on the machine, for the table")
    args = ap.parse_args()
    torch.set_num_threads(1)
    many = TORCH_DEFAULT_THREADS
    limit: list[float] = []
    rates: dict[str, list[float]] = {"ascent": [], "sb3-1": [], f"sb3-{many}": []}
    for r in range(args.repeats):
        limit.append(env_only(args.env, 2048))
        order = list(rates)
        for who in order[r % 3:] + order[:r % 3]:
            rate = (run_ascent(args.env, args.steps, r) if who == "ascent"
                    else run_sb3(args.env, args.steps, r, threads=int(who.partition("-")[2])))
            rates[who].append(rate)
            print(f"repeat {r}: {who} {rate:,.0f} steps/s (envs alone {limit[-1]:,.0f})", flush=True)
    ours, one, default = rates["ascent"], rates["sb3-1"], rates[f"sb3-{many}"]
    ratios = [a / max(b, c) for a, b, c in zip(ours, one, default)]
    text = (f"\n## {time.strftime('%Y-%m-%d %H:%M')} — {args.env}, {args.steps:,} steps, {args.repeats} repeats"
            f"{', ' + args.note if args.note else ''}, {describe_host()}\n\n"
            f"| envs alone (steps/s) | SB3, 1 thread | SB3, {many} threads (torch's default) | ascent (preset) "
            "| ascent / faster SB3 (min–max) |\n|---|---|---|---|---|\n"
            f"| {statistics.median(limit):,.0f} | {statistics.median(one):,.0f} | {statistics.median(default):,.0f} "
            f"| {statistics.median(ours):,.0f} | {statistics.median(ratios):.2f}× ({min(ratios):.2f}–{max(ratios):.2f}) |\n")
    print(text)
    with open(Path(__file__).parent / "results" / "atari_throughput.md", "a") as f:
        f.write(text)


if __name__ == "__main__":
    main()
