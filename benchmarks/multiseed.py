"""Many seeds against one, as a user runs them: PPO on CartPole-v1 with its preset, 50k steps per
seed (stopping at the env's threshold), from the shell; each seed's final policy is then evaluated. One seed (`ascent train ... --seed 0`)
then K seeds (`--seeds K`: one ordinary run per seed in a pool of worker processes), alternating,
`--repeats` times; the ratio of medians of wall time, and how many seeds solved.

    python benchmarks/multiseed.py --seeds 16 [--repeats 2]

Writes benchmarks/results/multiseed.md.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import ascent as ascent_api

sys.path.insert(0, str(Path(__file__).resolve().parent))
from host import describe as describe_host  # noqa: E402


def _wall(args: list[str]) -> float:
    t = time.perf_counter()
    subprocess.run(args, check=True, capture_output=True)
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=16)
    ap.add_argument("--steps", type=int, default=50_000)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a config field on both sides, as ascent train --set (for candidate presets)")
    args = ap.parse_args()
    ascent = str(Path(sys.executable).parent / "ascent")
    common = ["train", "ppo", "CartPole-v1", "--steps", str(args.steps), "--quiet",
              *(a for kv in args.set for a in ("--set", kv))]
    ones, manys, solved, solved_det = [], [], [], []
    for r in range(args.repeats):
        tmp = Path(tempfile.mkdtemp())
        ones.append(_wall([ascent, *common, "--seed", "0", "--out", str(tmp / "one")]))
        manys.append(_wall([ascent, *common, "--seeds", str(args.seeds), "--out", str(tmp / "many")]))
        # solved: a 20-episode evaluation of the final policy >= 475 (the training average lags behind it)
        evals = [ascent_api.evaluate(tmp / "many" / f"seed_{k}", episodes=20)["mean_return"] for k in range(args.seeds)]
        solved.append(sum(e >= 475 for e in evals))
        # and deterministic, SB3's convention (evaluate_policy's default)
        det = [ascent_api.evaluate(tmp / "many" / f"seed_{k}", episodes=20, deterministic=True)["mean_return"]
               for k in range(args.seeds)]
        solved_det.append(sum(e >= 475 for e in det))
        print(f"repeat {r}: one seed {ones[-1]:.1f} s, {args.seeds} seeds {manys[-1]:.1f} s, "
              f"{solved[-1]}/{args.seeds} solved (20-episode evaluation >= 475; deterministic: {solved_det[-1]})", flush=True)
    one, many = statistics.median(ones), statistics.median(manys)
    line = (f"PPO CartPole-v1 preset, {args.steps:,} steps per seed, wall time from the shell: one seed {one:.1f} s, "
            f"{args.seeds} seeds {many:.1f} s (**{many / one:.2f}×** one seed; medians of {args.repeats}); "
            f"{min(solved)}/{args.seeds} seeds solved (20-episode stochastic evaluation of the final policy >= 475), "
            f"{min(solved_det)}/{args.seeds} by the deterministic one. Command: "
            f"`python benchmarks/multiseed.py --seeds {args.seeds} --repeats {args.repeats}"
            f"{''.join(f' --set {kv}' for kv in args.set)}`")
    print(line)
    with open(Path(__file__).parent / "results" / "multiseed.md", "a") as f:
        f.write(f"\n{time.strftime('%Y-%m-%d')} ({describe_host()}): {line}\n")


if __name__ == "__main__":
    main()
