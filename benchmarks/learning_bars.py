"""Learning bars: train once, evaluate 20 stochastic episodes every --chunk steps from inside the run, report the first solve.

    python benchmarks/learning_bars.py --algo ppo --env CartPole-v1 --seeds 3 --budget 100000
    python benchmarks/learning_bars.py --algo ppo --env Pendulum-v1 --seeds 3 --budget 100000 --threshold -200

Training wall time excludes evaluation. Appends a Markdown row to benchmarks/results/learning_bars.md.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import tempfile
import time
from pathlib import Path

import torch

import ascent

THRESHOLDS = {"CartPole-v1": 475.0, "Pendulum-v1": -200.0, "InvertedPendulum-v5": 1000.0}


def solve(algo: str, env: str, seed: int, budget: int, chunk: int, threshold: float, sets: dict) -> dict:
    """One continuous run, evaluated every ``chunk`` steps from inside the loop (``eval_every``: 20
    stochastic episodes, not counted as training time), stopped at the first evaluation that
    reaches ``threshold``: the same measurement SB3's side makes with its callback in one
    ``learn()``. (This script once stopped and resumed the run at every chunk, which charged each
    resume's start-up to ascent's training time.)"""
    out = Path(tempfile.mkdtemp()) / "run"
    values = {**sets, "eval_every": chunk, "eval_episodes": 20, "eval_deterministic": False}
    run = ascent.train(algo, env, seed=seed, steps=budget, target=float("inf"), out=out, progress=False,
                       overrides=values, on_update=lambda e: e.evaluation is None or e.evaluation < threshold)
    with open(out / "evaluations.csv") as f:
        evals = [(int(r["step"]), float(r["time"]), float(r["mean_return"])) for r in csv.DictReader(f)]
    first = next(((steps, seconds) for steps, seconds, score in evals if score >= threshold), None)
    return {"solved": first is not None, "steps": first[0] if first else None,
            "seconds": first[1] if first else None, "final": evals[-1][2], "sps": run.steps / run.train_seconds,
            "best": max(s for _, _, s in evals), "evals": evals}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--algo", required=True)
    ap.add_argument("--env", required=True)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--budget", type=int, default=100_000)
    ap.add_argument("--chunk", type=int, default=4096)
    ap.add_argument("--threshold", type=float)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--scratch", action="store_true", help="write to results/scratch.md (tuning runs)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    threshold = args.threshold if args.threshold is not None else THRESHOLDS[args.env]
    sets = dict(s.split("=", 1) for s in args.set)
    rows = []
    start = time.perf_counter()
    for seed in range(args.seeds):
        r = solve(args.algo, args.env, seed, args.budget, args.chunk, threshold, sets)
        rows.append(r)
        print(f"seed {seed}: {r}", flush=True)
    solved = [r for r in rows if r["solved"]]
    steps = sorted(r["steps"] for r in solved)
    secs = sorted(r["seconds"] for r in solved)
    cmd = (f"python benchmarks/learning_bars.py --algo {args.algo} --env {args.env} --seeds {args.seeds} "
           f"--budget {args.budget} --chunk {args.chunk}" + "".join(f" --set {s}" for s in args.set))
    finals = ", ".join(f"{r['final']:.0f}" for r in rows)
    row = (f"| {args.algo} | {args.env} | eval ≥ {threshold:g}: {len(solved)}/{len(rows)} within {args.budget:,} steps "
           f"| {', '.join(f'{s:,}' for s in steps) or '—'} "
           f"| {(f'{statistics.median(secs):.1f}') if secs else '—'} "
           f"| {finals} | {statistics.median(r['sps'] for r in rows):,.0f} | `{cmd}` |")
    print(row)
    path = Path(__file__).parent / "results" / ("learning_bars.md" if not args.scratch else "scratch.md")
    if not path.exists():
        path.write_text("| algo | env | solved | env steps at first solve | median train s to solve "
                        "| last eval per seed | steps/s | command |\n|---|---|---|---|---|---|---|---|\n")
    with open(path, "a") as f:
        f.write(row + "\n")
    print(f"total {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
