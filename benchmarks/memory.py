"""Memory stays flat on long runs: PPO on CartPole-v1 for 1M steps, peak RSS at 100k and at 1M.

    python benchmarks/memory.py [--steps 1000000]

The run pauses at 100k steps (checkpointed), records the process's peak RSS, resumes to the end
in the same process and records it again. Appends the result to benchmarks/results/memory.md.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
from pathlib import Path

import torch

import ascent


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux reports KiB


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--first", type=int, default=100_000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    out = Path(tempfile.mkdtemp()) / "run"
    first = ascent.train("ppo", "CartPole-v1", seed=0, steps=args.steps, target=float("inf"), out=out,
                         progress=False, stop_at_steps=args.first)
    at_first = peak_rss_mib()
    last = ascent.train("ppo", resume=out, progress=False)
    at_end = peak_rss_mib()
    change = (at_end - at_first) / at_first * 100
    line = (f"| PPO CartPole-v1 | peak RSS {at_first:.0f} MiB at {first.steps:,} steps | {at_end:.0f} MiB at "
            f"{last.steps:,} steps | {change:+.1f}% | `python benchmarks/memory.py --steps {args.steps}` |")
    print(line)
    path = Path(__file__).parent / "results" / "memory.md"
    if not path.exists():
        path.write_text("| run | at the first mark | at the end | change | command |\n|---|---|---|---|---|\n")
    with open(path, "a") as f:
        f.write(line + "\n")


if __name__ == "__main__":
    main()
