"""Many seeds against one, as a user runs them: PPO on CartPole-v1 with its preset, 50k steps per
seed (stopping at the env's threshold), from the shell. One seed (`ascent train ... --seed 0`)
then K seeds (`--seeds K`: one ordinary run per seed in a pool of worker processes), alternating,
`--repeats` times; the ratio of medians of wall time, and how many seeds solved.

    python benchmarks/multiseed.py --seeds 16 [--repeats 2]

Writes benchmarks/results/multiseed.md.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _wall(args: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(args, check=True, capture_output=True)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--steps", type=int, default=50_000)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()
    ascent = str(Path(sys.executable).parent / "ascent")
    common = ["train", "ppo", "CartPole-v1", "--steps", str(args.steps), "--quiet"]
    ones, manys, solved = [], [], []
    for r in range(args.repeats):
        tmp = Path(tempfile.mkdtemp())
        ones.append(_wall([ascent, *common, "--seed", "0", "--out", str(tmp / "one")]))
        manys.append(_wall([ascent, *common, "--seeds", str(args.seeds), "--out", str(tmp / "many")]))
        finished = [json.loads((tmp / "many" / f"seed_{k}" / "checkpoint.json").read_text())["counters"]["finished"]
                    for k in range(args.seeds)]
        solved.append(sum(f.startswith("reached") for f in finished))
        print(f"repeat {r}: one seed {ones[-1]:.1f} s, {args.seeds} seeds {manys[-1]:.1f} s, "
              f"{solved[-1]}/{args.seeds} reached the threshold", flush=True)
    one, many = statistics.median(ones), statistics.median(manys)
    line = (f"PPO CartPole-v1 preset, {args.steps:,} steps per seed, wall time from the shell: one seed {one:.1f} s, "
            f"{args.seeds} seeds {many:.1f} s (**{many / one:.2f}×** one seed; medians of {args.repeats}); "
            f"{min(solved)}/{args.seeds} seeds reached 475. Command: "
            f"`python benchmarks/multiseed.py --seeds {args.seeds} --repeats {args.repeats}`")
    print(line)
    (Path(__file__).parent / "results" / "multiseed.md").write_text(line + "\n")


if __name__ == "__main__":
    main()
