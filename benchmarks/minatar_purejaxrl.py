"""PureJaxRL's PPO on gymnax's Breakout-MinAtar at ascent's MinAtar preset settings, for the return
at a step budget beside ascent's on the same game.

    python -m venv peers-jax && peers-jax/bin/pip install "jax[cpu]" "gymnax<1" flax optax distrax
    peers-jax/bin/python benchmarks/minatar_purejaxrl.py --steps 1000000 --seeds 1
    ascent train ppo MinAtar/Breakout-v1 --steps 1000000 --out runs/breakout-gymnax-rules \
        --env-kwargs sticky_action_prob=0.0 --env-kwargs difficulty_ramping=false

The peer is ``../shared/peers/purejaxrl/ppo.py`` as shipped (``--peer`` elsewhere), called the way
its ``__main__`` does, with the preset's PPO settings where it has them: 64 envs x 128 steps, 4
epochs of 8 minibatches, lr 5e-4 annealed, gamma 0.99, GAE 0.95, clip 0.2, entropy 0.01, value
0.5, max grad norm 0.5, ReLU. Its network is its own (64-64 MLPs on the flattened frames, where
ascent's preset has a small CNN). gymnax's Breakout has no sticky actions and no difficulty
ramping, which the ``minatar`` package's (ascent's ``MinAtar/Breakout-v1``) has by default; the
ascent side of a comparison turns both off through ``env_kwargs``. Reported per seed: the mean
return of the last 100 episodes finished by the end, and the wall time with the jit compile apart.
Appends to benchmarks/results/minatar.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--peer", default=str(HERE.parent.parent / "shared" / "peers" / "purejaxrl"))
    ap.add_argument("--results", default=str(HERE / "results" / "minatar.md"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a field of the peer's config (e.g. GAMMA=0.999), as a number")
    args = ap.parse_args()
    sys.path.insert(0, args.peer)
    import jax
    import numpy as np
    from ppo import make_train  # the peer's file

    config = {"LR": 5e-4, "NUM_ENVS": 64, "NUM_STEPS": 128, "TOTAL_TIMESTEPS": args.steps, "UPDATE_EPOCHS": 4,
              "NUM_MINIBATCHES": 8, "GAMMA": 0.99, "GAE_LAMBDA": 0.95, "CLIP_EPS": 0.2, "ENT_COEF": 0.01,
              "VF_COEF": 0.5, "MAX_GRAD_NORM": 0.5, "ACTIVATION": "relu", "ENV_NAME": "Breakout-MinAtar",
              "ANNEAL_LR": True, "DEBUG": False}
    for item in args.set:
        key, _, value = item.partition("=")
        if key not in config:
            raise SystemExit(f"error: --set {item}: the peer's config has no {key}")
        config[key] = type(config[key])(float(value))
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        key = jax.random.PRNGKey(seed)
        t0 = time.perf_counter()
        compiled = jax.jit(make_train(config)).lower(key).compile()
        compile_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        out = jax.block_until_ready(compiled(key))
        train_s = time.perf_counter() - t0
        returns = np.asarray(out["metrics"]["returned_episode_returns"])  # [updates, steps, envs]
        ended = np.asarray(out["metrics"]["returned_episode"])
        finished = returns[ended]  # in time order, update by update and step by step
        last100 = float(finished[-100:].mean())
        rows.append((seed, last100, len(finished), compile_s, train_s))
        print(f"seed {seed}: last-100 average {last100:.1f} over {len(finished):,} episodes; "
              f"train {train_s:.0f} s (+ compile {compile_s:.0f} s)", flush=True)

    stamp = time.strftime("%Y-%m-%d %H:%M")
    lines = [f"\n## {stamp} — PureJaxRL's PPO on gymnax's Breakout-MinAtar, {args.steps:,} steps, the preset's "
             f"settings\n", f"`peers-jax/bin/python benchmarks/minatar_purejaxrl.py --steps {args.steps} --seeds "
             f"{args.seeds} --first-seed {args.first_seed}{''.join(' --set ' + x for x in args.set)}` "
             f"(jax {jax.__version__}, CPU)\n",
             "| seed | last-100 training average | episodes | training s | compile s |", "|---|---|---|---|---|"]
    lines += [f"| {s} | {r:.1f} | {n:,} | {t:.0f} | {c:.0f} |" for s, r, n, c, t in rows]
    with open(args.results, "a") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
