"""Factorised actions: ascent's PPO against SB3's PPO on ``ascent/DigitMatch-v0`` (name the two
digits shown one-hot: MultiDiscrete([3, 3]) actions, one step an episode) or, with ``--env
ascent/BitCopy-v0``, MultiBinary(4) (copy the four bits shown), alternating per seed.

    python benchmarks/multi_discrete.py --steps 50000 --seeds 3 [--env ascent/BitCopy-v0] [--ascent-only]

Both sides use SB3's PPO defaults, which are also ascent's: one env, 2,048 steps an update, 10
epochs of 64-sample minibatches, lr 3e-4, gamma 0.99, GAE 0.95, clip 0.2, two tanh layers of 64,
orthogonal init; one torch thread. Reported per run: the final policy's deterministic score over
100 episodes (1.0: every digit or bit right), the training seconds and steps/s; then medians over seeds
and ascent's steps/s against SB3's. ``--ascent-only`` leaves SB3 out (to compare two commits of
ascent on one machine). Appended to benchmarks/results/multi_discrete.md.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import ascent

sys.path.insert(0, str(Path(__file__).resolve().parent))
from results_file import append, cell, heading, ratio_line  # noqa: E402

EPISODES = 100


def run_ascent(env_id: str, seed: int, steps: int, out: Path) -> dict[str, float]:
    run = ascent.train("ppo", env_id, seed=seed, steps=steps, target=None, out=out, progress=False, curves=False)
    final = ascent.evaluate(run.run_dir, episodes=EPISODES, deterministic=True, seed=10_000 + seed)["mean_return"]
    return {"final": final, "seconds": run.train_seconds, "steps_per_s": run.steps / run.train_seconds}


def run_sb3(env_id: str, seed: int, steps: int) -> dict[str, float]:
    from stable_baselines3 import PPO

    model = PPO("MlpPolicy", gym.make(env_id), seed=seed, verbose=0, device="cpu")
    began = time.perf_counter()
    model.learn(total_timesteps=steps)
    seconds = time.perf_counter() - began
    test = gym.make(env_id)
    scores = []
    for i in range(EPISODES):
        obs, _ = test.reset(seed=10_000 + seed + i)
        action, _ = model.predict(obs, deterministic=True)
        scores.append(float(test.step(action)[1]))
    return {"final": float(np.mean(scores)), "seconds": seconds, "steps_per_s": model.num_timesteps / seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50_000)
    parser.add_argument("--env", default="ascent/DigitMatch-v0")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--ascent-only", action="store_true", help="leave SB3 out")
    parser.add_argument("--label", default="", help="a note on the ascent row (a commit)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    sides = ["ascent"] + ([] if args.ascent_only else ["SB3"])
    results: dict[str, list[dict[str, float]]] = {s: [] for s in sides}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.seeds):
            for side in sides:
                r = (run_sb3(args.env, seed, args.steps) if side == "SB3"
                     else run_ascent(args.env, seed, args.steps, Path(tmp) / f"s{seed}"))
                results[side].append(r)
                print(f"seed {seed} {side}: final {r['final']:.3f}, {r['seconds']:.1f} s, {r['steps_per_s']:,.0f} steps/s",
                      flush=True)
    label = f" ({args.label})" if args.label else ""
    lines = [heading(f"PPO {args.env}, {args.steps:,} steps, {args.seeds} seeds"),
             f"`python benchmarks/multi_discrete.py --env {args.env} --steps {args.steps} --seeds {args.seeds}"
             f"{' --ascent-only' if args.ascent_only else ''}`\n",
             "| side | final deterministic score (median; per seed) | training s (median) | steps/s (median) |",
             "|---|---|---|---|"]
    for side, rs in results.items():
        lines.append(f"| {side}{label if side == 'ascent' else ''} | {cell(rs, 'final', '{:.3f}', seeds=True)} "
                     f"| {cell(rs, 'seconds', '{:.1f}')} | {cell(rs, 'steps_per_s', '{:,.0f}')} |")
    if "SB3" in results:
        lines.append(ratio_line("ascent against SB3", results["ascent"], results["SB3"]))
    append("multi_discrete.md", "MultiDiscrete and MultiBinary actions (`python benchmarks/multi_discrete.py`)",
           "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
