"""Raw env stepping speed: ascent's native batched envs against Gymnasium's vector envs.

    python benchmarks/env_throughput.py --envs 64 1024 4096

Random actions, drawn before timing; every implementation autoresets (Gymnasium's in its
default NEXT_STEP mode, ascent's native envs in the same step, keeping the final observation).
CartPole-v1 is compared with Gymnasium's own vectorised CartPoleVectorEnv (NumPy, one array
op per step for all envs), Pendulum-v1, which has none, with SyncVectorEnv. Reports env steps
per second (median of --repeats timings) and writes benchmarks/results/env_throughput.md.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from ascent.envs import make_env


def _time(step: Callable[[int], None], iters: int, repeats: int, n: int) -> float:
    step(0)  # warm-up
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        for i in range(iters):
            step(i)
        rates.append(n * iters / (time.perf_counter() - t))
    return statistics.median(rates)


def native(env_id: str, n: int, iters: int, repeats: int) -> float:
    env = make_env(env_id, n, backend="torch")
    env.reset(seed=0)
    if env.action.kind == "discrete":
        actions = torch.randint(0, 2, (iters, n))
    else:
        actions = torch.rand(iters, n, 1) * 4 - 2
    return _time(lambda i: env.step(actions[i]), iters, repeats, n)


def gymnasium_vec(env_id: str, n: int, iters: int, repeats: int) -> float:
    mode = "vector_entry_point" if gym.spec(env_id).vector_entry_point else "sync"
    env = gym.make_vec(env_id, num_envs=n, vectorization_mode=mode)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    if isinstance(env.single_action_space, gym.spaces.Discrete):
        actions = rng.integers(0, 2, (iters, n))
    else:
        actions = rng.uniform(-2, 2, (iters, n, 1)).astype(np.float32)
    rate = _time(lambda i: env.step(actions[i]), iters, repeats, n)
    env.close()
    return rate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--envs", type=int, nargs="+", default=[64, 1024, 4096])
    ap.add_argument("--transitions", type=int, default=2_000_000, help="per timing, split over the envs")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    for env_id in ("CartPole-v1", "Pendulum-v1"):
        for n in args.envs:
            iters = max(args.transitions // n, 20)
            if env_id == "Pendulum-v1":
                iters = max(iters // 10, 20)  # SyncVectorEnv steps each env in Python
            ours = native(env_id, n, iters, args.repeats)
            theirs = gymnasium_vec(env_id, n, iters, args.repeats)
            peer = "CartPoleVectorEnv" if env_id == "CartPole-v1" else "SyncVectorEnv"
            rows.append(f"| {env_id} | {n:,} | {ours / 1e6:.2f}M | {peer} {theirs / 1e6:.2f}M | **{ours / theirs:.2f}×** |")
            print(rows[-1], flush=True)
    table = ("| env | envs | ascent native (steps/s) | Gymnasium (steps/s) | ratio |\n|---|---|---|---|---|\n"
             + "\n".join(rows))
    cmd = "python benchmarks/env_throughput.py --envs " + " ".join(map(str, args.envs))
    out = Path(__file__).parent / "results" / "env_throughput.md"
    out.write_text(f"Command: `{cmd}` (random actions, one torch thread, median of {args.repeats})\n\n{table}\n")
    print(table)


if __name__ == "__main__":
    main()
