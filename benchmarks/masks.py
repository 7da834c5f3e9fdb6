"""Action masks on Gymnasium's Taxi-v4: ascent's PPO with the env's mask, the same run without it, and
sb3-contrib's MaskablePPO, alternating per seed.

    pip install sb3-contrib
    python benchmarks/masks.py --steps 100000 --seeds 3

Taxi-v4 gives ``info["action_mask"]``: a pickup or drop-off where none can happen is masked (and
costs -10 when taken). All three use MaskablePPO's defaults, which are also ascent's PPO defaults:
one env, 2,048 steps an update, 10 epochs of 64-sample minibatches, lr 3e-4, gamma 0.99, GAE 0.95,
clip 0.2, two tanh layers of 64, orthogonal init; Taxi's Discrete(500) state one-hot on both sides;
one torch thread. MaskablePPO reads the mask through ``ActionMasker`` (Taxi's own
``action_mask(state)``, what its info carries). Reported per run: the deterministic and the sampled
evaluation of the final policy (20 episodes each, with masks where the policy was trained with
them; a deterministic policy can circle forever from a start it has not learned), the last 100
training episodes' mean return, the training seconds and steps/s; then the medians over seeds and
ascent's steps/s against MaskablePPO's. Appended to benchmarks/results/masks.md.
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

ENV = "Taxi-v4"


def run_ascent(seed: int, steps: int, masks: bool, out: Path) -> dict[str, float]:
    run = ascent.train("ppo", ENV, seed=seed, steps=steps, target=float("inf"), out=out, progress=False, curves=False,
                       overrides={"action_masks": masks})
    final = ascent.evaluate(run.run_dir, episodes=20, deterministic=True, seed=10_000 + seed)["mean_return"]
    sampled = ascent.evaluate(run.run_dir, episodes=20, deterministic=False, seed=10_000 + seed)["mean_return"]
    return {"final": final, "sampled": sampled, "last100": float(np.mean(run.episode_returns[-100:])), "seconds": run.train_seconds,
            "steps_per_s": run.steps / run.train_seconds}


def run_maskable(seed: int, steps: int) -> dict[str, float]:
    from sb3_contrib import MaskablePPO
    from sb3_contrib.common.wrappers import ActionMasker
    from stable_baselines3.common.monitor import Monitor

    def mask_of(env: gym.Env) -> np.ndarray:
        base = env.unwrapped
        return base.action_mask(base.s).astype(bool)  # type: ignore[attr-defined]

    env = ActionMasker(Monitor(gym.make(ENV)), mask_of)
    model = MaskablePPO("MlpPolicy", env, seed=seed, verbose=0, device="cpu")
    began = time.perf_counter()
    model.learn(total_timesteps=steps)
    seconds = time.perf_counter() - began
    returns = env.env.get_episode_rewards()  # type: ignore[attr-defined]
    test = ActionMasker(gym.make(ENV), mask_of)

    def evaluate(deterministic: bool) -> float:
        scores = []
        for i in range(20):
            obs, _ = test.reset(seed=10_000 + seed + i)
            done, score = False, 0.0
            while not done:
                action, _ = model.predict(obs, deterministic=deterministic, action_masks=mask_of(test))
                obs, reward, terminated, truncated, _ = test.step(int(action))
                score += float(reward)
                done = terminated or truncated
            scores.append(score)
        return float(np.mean(scores))

    return {"final": evaluate(True), "sampled": evaluate(False), "last100": float(np.mean(returns[-100:])), "seconds": seconds,
            "steps_per_s": model.num_timesteps / seconds}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--no-sb3", action="store_true", help="leave MaskablePPO out")
    args = parser.parse_args()
    torch.set_num_threads(1)
    variants = ["ascent, masked", "ascent, unmasked"] + ([] if args.no_sb3 else ["MaskablePPO"])
    results: dict[str, list[dict[str, float]]] = {v: [] for v in variants}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.seeds):
            for v in variants:
                if v == "MaskablePPO":
                    r = run_maskable(seed, args.steps)
                else:
                    r = run_ascent(seed, args.steps, v == "ascent, masked", Path(tmp) / f"{v[-8:]}-{seed}")
                results[v].append(r)
                print(f"seed {seed} {v}: final {r['final']:.2f}, sampled {r['sampled']:.2f}, last-100 {r['last100']:.2f}, "
                      f"{r['seconds']:.1f} s, {r['steps_per_s']:,.0f} steps/s", flush=True)
    lines = [heading(f"PPO {ENV}, {args.steps:,} steps, {args.seeds} seeds"),
             "| variant | final deterministic (median; per seed) | final sampled (median; per seed) "
             "| last-100 training (median) | training s (median) | steps/s (median) |", "|---|---|---|---|---|---|"]
    for v, rs in results.items():
        lines.append(f"| {v} | {cell(rs, 'final', seeds=True)} | {cell(rs, 'sampled', seeds=True)} | {cell(rs, 'last100')} "
                     f"| {cell(rs, 'seconds', '{:.1f}')} | {cell(rs, 'steps_per_s', '{:,.0f}')} |")
    if "MaskablePPO" in results:
        lines.append(ratio_line("ascent masked against MaskablePPO", results["ascent, masked"], results["MaskablePPO"]))
    append("masks.md", "Action masks (`python benchmarks/masks.py`)", "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
