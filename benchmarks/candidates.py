"""The issue's speed candidates, each measured in one run rather than assumed.

    python benchmarks/candidates.py [--repeats 3] [--steps 40000]

1. ``torch.no_grad`` against ``torch.inference_mode`` around the collector's sample (the compiled
   sampler and the tensor path), µs per call for 8 CartPole observations;
2. one torch thread against two, training steps/s of A2C and PPO with the zoo's CartPole settings
   on Gymnasium's env (subprocesses, alternating);
3. updates.csv written every update against every 100th (``log_every``), A2C as above;
4. evaluation of 20 episodes batched (20 envs at once, ``run_episodes``'s default) against one
   env at a time;
5. Gymnasium's own numpy-vectorised ``CartPoleVectorEnv`` against the adapter's sync step of 8
   ``CartPoleEnv``s, µs per step with random actions.

Medians over ``--repeats``; appends a Markdown table to benchmarks/results/candidates.md.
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

ROOT = Path(__file__).resolve().parent.parent
A2C_ZOO = {"env_backend": "gymnasium", "num_envs": 8, "num_steps": 5, "lr": 0.0007, "ent_coef": 0.0,
           "optimizer": "rmsprop"}
PPO_ZOO = {"env_backend": "gymnasium", "num_envs": 8, "num_steps": 32, "minibatch_size": 256, "epochs": 20,
           "lr": 0.001, "gae_lambda": 0.8, "gamma": 0.98, "ent_coef": 0.0}


def _per_call(fn, calls: int = 5000, rounds: int = 5) -> float:
    """Best of ``rounds`` of ``calls`` calls, µs per call (the least-disturbed round)."""
    best = float("inf")
    for _ in range(rounds):
        t = time.perf_counter()
        for _ in range(calls):
            fn()
        best = min(best, (time.perf_counter() - t) / calls * 1e6)
    return best


def grad_modes() -> dict[str, float]:
    import torch

    from ascent.distributions import ActionSpec
    from ascent.policy import ActorCritic, _forward

    torch.set_num_threads(1)
    policy = ActorCritic(4, ActionSpec("discrete", 2))
    obs = torch.randn(8, 4)
    out = {}
    for mode_name, mode in (("no_grad", torch.no_grad), ("inference_mode", torch.inference_mode)):
        with mode():
            out[f"compiled sampler, {mode_name}"] = _per_call(lambda: policy.sample(obs))
            out[f"tensor sampler, {mode_name}"] = _per_call(lambda: policy.head.sample(_forward(policy.actor, obs)))
    return out


def train_child(algo: str, steps: int, sets: dict, threads: int, log_every: int) -> float:
    import torch

    import ascent

    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory() as tmp:
        run = ascent.train(algo, "CartPole-v1", seed=0, steps=steps, target=float("inf"), out=Path(tmp) / "r",
                           progress=False, overrides=sets, log_every=log_every)
    return run.steps / run.train_seconds


def _train(algo: str, steps: int, sets: dict, threads: int = 1, log_every: int = 1) -> float:
    cmd = [sys.executable, __file__, "--child", json.dumps([algo, steps, sets, threads, log_every])]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=ROOT)
    return float(out.stdout.strip().splitlines()[-1])


def evaluation(episodes: int = 20) -> dict[str, float]:
    import torch

    from ascent.distributions import ActionSpec
    from ascent.evaluate import run_episodes
    from ascent.policy import ActorCritic

    torch.set_num_threads(1)
    torch.manual_seed(0)
    policy = ActorCritic(4, ActionSpec("discrete", 2))
    out = {}
    for name, envs in (("batched (20 envs)", None), ("one env at a time", 1)):
        t = time.perf_counter()
        run_episodes(policy, "CartPole-v1", episodes, num_envs=envs)
        out[name] = time.perf_counter() - t
    return out


def vector_envs(steps: int = 3000) -> dict[str, float]:
    import gymnasium as gym
    import numpy as np
    import torch

    from ascent.envs import make_env

    rng = np.random.default_rng(0)
    actions = rng.integers(0, 2, size=(steps, 8))
    native_vec = gym.make_vec("CartPole-v1", num_envs=8, vectorization_mode="vector_entry_point")
    native_vec.reset(seed=0)
    adapter = make_env("CartPole-v1", 8)
    adapter.reset(seed=0)
    out = {}
    for name, step in (("CartPoleVectorEnv (NumPy-vectorised)", lambda a: native_vec.step(a)),
                       ("adapter sync step, 8 CartPoleEnv", lambda a: adapter.step(torch.from_numpy(a)))):
        best = float("inf")
        for _ in range(3):
            t = time.perf_counter()
            for a in actions:
                step(a)
            best = min(best, (time.perf_counter() - t) / steps * 1e6)
        out[name] = best
    native_vec.close()
    adapter.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=40_000)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(train_child(*json.loads(args.child)))
        return
    rows: list[tuple[str, str, str]] = []
    modes = grad_modes()
    for path in ("compiled sampler", "tensor sampler"):
        rows.append((f"collector sample, {path} (µs per call, 8 obs)", f"no_grad {modes[f'{path}, no_grad']:.1f}",
                     f"inference_mode {modes[f'{path}, inference_mode']:.1f}"))
    runs: dict[str, list[float]] = {}
    cases = {
        "A2C zoo, 1 thread": ("a2c", A2C_ZOO, 1, 1), "A2C zoo, 2 threads": ("a2c", A2C_ZOO, 2, 1),
        "PPO zoo, 1 thread": ("ppo", PPO_ZOO, 1, 1), "PPO zoo, 2 threads": ("ppo", PPO_ZOO, 2, 1),
        "A2C zoo, log_every=100": ("a2c", A2C_ZOO, 1, 100),
    }
    for _ in range(args.repeats):
        for name, (algo, sets, threads, log_every) in cases.items():
            runs.setdefault(name, []).append(_train(algo, args.steps, sets, threads, log_every))
    med = {k: statistics.median(v) for k, v in runs.items()}
    for algo in ("A2C", "PPO"):
        one, two = med[f"{algo} zoo, 1 thread"], med[f"{algo} zoo, 2 threads"]
        rows.append((f"{algo} zoo settings, Gymnasium env (training steps/s)", f"1 thread {one:,.0f}",
                     f"2 threads {two:,.0f} ({two / one:.2f}×)"))
    every, sparse = med["A2C zoo, 1 thread"], med["A2C zoo, log_every=100"]
    rows.append(("A2C zoo, updates.csv (training steps/s)", f"every update {every:,.0f}",
                 f"every 100th {sparse:,.0f} ({sparse / every:.2f}×)"))
    ev = evaluation()
    rows.append(("evaluate 20 CartPole episodes, random policy (s)", f"batched {ev['batched (20 envs)']:.3f}",
                 f"one env at a time {ev['one env at a time']:.3f}"))
    venv = vector_envs()
    a, b = venv["CartPoleVectorEnv (NumPy-vectorised)"], venv["adapter sync step, 8 CartPoleEnv"]
    rows.append(("8 CartPoles, one step with random actions (µs)", f"CartPoleVectorEnv {a:.1f}",
                 f"adapter over 8 CartPoleEnv {b:.1f}"))
    lines = [f"Command: `python benchmarks/candidates.py --repeats {args.repeats} --steps {args.steps}` "
             f"(training rows: medians of {args.repeats}, alternating subprocesses)", "",
             "| candidate | one way | the other |", "|---|---|---|"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    text = "\n".join(lines) + "\n"
    print(text)
    with open(ROOT / "benchmarks" / "results" / "candidates.md", "a") as f:
        f.write(text + "\n")


if __name__ == "__main__":
    main()
