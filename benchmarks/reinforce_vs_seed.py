"""REINFORCE with baseline on CartPole-v1: ascent's preset against the seed's listing, same run.

    python benchmarks/reinforce_vs_seed.py --seeds 5

Alternates the two per seed (one process, one torch thread each: for these small networks one
thread is about as fast as two). Success = 100-episode average >= 495 within 1,000 episodes.
Writes benchmarks/results/reinforce_vs_seed.md.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from seed_listing import train_seed_listing  # noqa: E402

import ascent  # noqa: E402


def best_avg100(returns: list[float]) -> float:
    r = np.asarray(returns)
    if r.size < 100:
        return float("nan")
    c = np.cumsum(np.insert(r, 0, 0))
    return float(((c[100:] - c[:-100]) / 100).max())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--seed-episodes", type=int, default=1000, help="the listing's episode budget")
    ap.add_argument("--detached", action="store_true", help="also run the listing with only the advantage detached")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "reinforce_vs_seed.md"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows: dict[str, list[dict]] = {"seed listing": [], "ascent": []}
    if args.detached:
        rows["seed listing, advantage detached"] = []
    tmp = Path(tempfile.mkdtemp())
    for seed in range(args.seeds):
        rows["seed listing"].append(train_seed_listing(seed, args.seed_episodes))
        if args.detached:
            rows["seed listing, advantage detached"].append(train_seed_listing(seed, args.seed_episodes, detach=True))
        run = ascent.train("reinforce", "CartPole-v1", seed=seed, target=495, out=tmp / f"a{seed}", progress=False)
        rows["ascent"].append({"solved": run.solved, "episodes": run.episodes, "best_avg100": best_avg100(run.episode_returns),
                               "steps": run.steps, "seconds": run.train_seconds})
        for name, r in rows.items():
            x = r[-1]
            print(f"seed {seed} {name:34s} solved={x['solved']!s:5} episodes={x['episodes']:5d} "
                  f"best_avg100={x['best_avg100']:6.1f} steps={x['steps']:7d} {x['seconds']:6.1f} s "
                  f"{x['steps'] / x['seconds']:8.0f} steps/s", flush=True)

    def med(name: str, key: str) -> float:
        return statistics.median(r[key] for r in rows[name])

    us_per_step = {n: statistics.median(r["seconds"] / r["steps"] * 1e6 for r in rows[n]) for n in rows}
    lines = [
        "| implementation | solved (avg100 ≥ 495 within 1,000 episodes) | episodes (median) | best avg100 (min–max) "
        "| wall s (median, min–max) | µs per env step (median) |",
        "|---|---|---|---|---|---|",
    ]
    for n, r in rows.items():
        lines.append(
            f"| {n} | {sum(x['solved'] for x in r)}/{len(r)} | {med(n, 'episodes'):.0f} "
            f"| {min(x['best_avg100'] for x in r):.0f}–{max(x['best_avg100'] for x in r):.0f} "
            f"| {med(n, 'seconds'):.1f} ({min(x['seconds'] for x in r):.1f}–{max(x['seconds'] for x in r):.1f}) "
            f"| {us_per_step[n]:.1f} |")
    ratio = us_per_step["seed listing"] / us_per_step["ascent"]
    time_ratio = med("seed listing", "seconds") / med("ascent", "seconds")
    lines.append("")
    lines.append(f"Wall time per env step: ascent is **{ratio:.1f}×** lower than the seed's listing (medians, same run). "
                 f"Time to finish: the listing's median run takes {time_ratio:.1f}× ascent's median time to reach 495.")
    text = "\n".join(lines)
    print(text)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("Command: `python benchmarks/reinforce_vs_seed.py --seeds "
                              f"{args.seeds}{' --detached' if args.detached else ''}`\n\n{text}\n")


if __name__ == "__main__":
    main()
