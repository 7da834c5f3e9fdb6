"""Training steps/s with a sync vector env's envs in one process per core (``env_workers = 0``)
against all in the trainer (``env_workers = 1``), each preset's other settings unchanged.

    python benchmarks/env_workers.py ppo:Ant-v5 trpo:Hopper-v5 ppo:CartPole-v1 --repeats 3

Both settings give the same run, bit for bit (tests/test_envs.py), so only the speed is compared.
Each case first trains one uncounted warm-up run: the first run in a process pays one-time costs
(imports, compiled kernels), and counting it would favour whichever setting ran second. Then the
two settings alternate, ``--repeats`` runs each, and the table gives the medians, their ratio and
the share of CPU time the host stole meanwhile (the second process needs the second core).
CartPole runs on Gymnasium's env (its preset's native env has no processes to split) for 5× the
steps. Appended to benchmarks/results/env_workers.md.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from host import cpu_ticks, stolen_since
from host import describe as describe_host

import ascent


def rate(algo: str, env_id: str, workers: int, steps: int, extra: dict) -> float:
    """Env steps per second of one whole ``ascent.train`` call (start-up and curves included)."""
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        ascent.train(algo, env_id, steps=steps, out=Path(tmp) / "run", progress=False, target=None,
                     overrides={"env_workers": workers, **extra})
        return steps / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cases", nargs="+", metavar="ALGO:ENV")
    ap.add_argument("--steps", type=int, default=20_480)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "env_workers.md"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    lines = [f"\n## {time.strftime('%Y-%m-%d %H:%M')} — {args.repeats} alternating runs per setting after a warm-up, "
             f"torch {torch.__version__}, {describe_host()}\n",
             "| case | steps | env_workers = 1 (steps/s) | env_workers = 0 | ratio of medians | CPU time stolen |",
             "|---|---|---|---|---|---|"]
    for case in args.cases:
        algo, env_id = case.split(":", 1)
        extra = {"env_backend": "gymnasium"} if env_id == "CartPole-v1" else {}
        steps = args.steps * (5 if env_id == "CartPole-v1" else 1)
        rate(algo, env_id, 1, steps // 4, extra)  # the warm-up, not counted
        ticks = cpu_ticks()
        runs: dict[int, list[float]] = {1: [], 0: []}
        for r in range(args.repeats):
            for workers in ((1, 0) if r % 2 == 0 else (0, 1)):
                runs[workers].append(rate(algo, env_id, workers, steps, extra))
        one, split = statistics.median(runs[1]), statistics.median(runs[0])
        stolen = stolen_since(ticks).removeprefix(", ").removesuffix(" of CPU time stolen by the host") or "?"
        row = (f"| {algo} {env_id} | {steps:,} | {one:,.0f} ({min(runs[1]):,.0f}–{max(runs[1]):,.0f}) | "
               f"{split:,.0f} ({min(runs[0]):,.0f}–{max(runs[0]):,.0f}) | {split / one:.2f}× | {stolen} |")
        print(row, flush=True)
        lines.append(row)
    text = "\n".join(lines) + "\n"
    print(text)
    with open(args.out, "a") as f:
        f.write(text)


if __name__ == "__main__":
    main()
