"""Many seeds batched against one: PPO on CartPole-v1, same config and step budget per seed.

    python benchmarks/multiseed.py --seeds 16 --big 64

Times a normal single-seed run (ascent.train), then K seeds batched in one process
(ascent.multiseed.train_seeds), evaluates every batched seed (20 stochastic episodes, solved at
>= 475), and for the big K reports the time per seed against K separate runs (K x the single
run's time). Appends to benchmarks/results/multiseed.md.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch

import ascent
from ascent.multiseed import train_seeds

SETS = {"env_backend": "torch", "torch_threads": 2}  # both cores, for the single run too


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--big", type=int, default=64)
    ap.add_argument("--steps", type=int, default=100_000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    tmp = Path(tempfile.mkdtemp())
    single = ascent.train("ppo", "CartPole-v1", seed=0, steps=args.steps, target=float("inf"), out=tmp / "single",
                          progress=False, overrides=SETS)
    print(f"single seed: {single.train_seconds:.1f} s for {single.steps:,} steps", flush=True)
    rows = []
    for K in (args.seeds, args.big):
        multi = train_seeds("ppo", "CartPole-v1", K, steps=args.steps, out=tmp / f"k{K}", progress=False, overrides=SETS)
        evals = [ascent.evaluate(d, episodes=20)["mean_return"] for d in multi.seed_dirs]
        solved = sum(e >= 475 for e in evals)
        ratio = multi.train_seconds / single.train_seconds
        per_seed = multi.train_seconds / K
        print(f"K={K}: {multi.train_seconds:.1f} s ({ratio:.2f}x one seed), {per_seed:.2f} s per seed vs "
              f"{single.train_seconds:.1f} s separately; {solved}/{K} solved; evals {[round(e) for e in evals]}", flush=True)
        rows.append(f"| {K} | {multi.train_seconds:.1f} | {ratio:.2f}× | {per_seed:.2f} s vs {single.train_seconds:.1f} s "
                    f"({single.train_seconds / per_seed:.1f}× less) | {solved}/{K} |")
    text = ("| seeds K | batched wall s | vs one seed | time per seed (batched vs separate) | solved (eval ≥ 475) |\n"
            "|---|---|---|---|---|\n" + "\n".join(rows) +
            f"\n\nOne seed alone: {single.train_seconds:.1f} s for {single.steps:,} steps. "
            f"PPO preset for CartPole-v1 with env_backend=torch and torch_threads=2 (both runs), {args.steps:,} steps per seed. "
            f"Command: `python benchmarks/multiseed.py --seeds {args.seeds} --big {args.big}`\n")
    print(text)
    (Path(__file__).parent / "results" / "multiseed.md").write_text(text)


if __name__ == "__main__":
    main()
