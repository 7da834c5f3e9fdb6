"""The fastest this machine could train a configuration, from FLOPs and the env's own cost.

    python benchmarks/limit.py --algo ppo --env CartPole-v1
    python benchmarks/limit.py --algo a2c --env CartPole-v1

Per env step a trainer must at least (1) step the env, (2) run the actor and critic forward
once to act and value the state, and (3) per epoch run both networks forward and backward on the
sample (backward ~ 2x forward). With M the multiply-accumulates of one sample through both
MLPs, that is 2M + epochs * 6M FLOPs per env step. The machine's rate is measured twice: a large
float32 matmul on one thread (the hardware's practical peak) and matmuls of the configuration's
own layer shapes at its minibatch size (the best a dense kernel achieves on them). The env cost
is the configured env stepped with random actions and no policy. The limit is

    steps/s <= 1 / (env seconds per step + FLOPs per step / FLOP rate)

and ascent's measured training steps/s (the preset, same env backend) is reported against it.
Appends to benchmarks/results/limit.md.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

import ascent
from ascent.config import make_config
from ascent.envs import make_env


def matmul_rate(m: int, k: int, n: int, repeats: int = 7) -> float:
    """FLOP/s of [m, k] @ [k, n] in float32."""
    a, b = torch.randn(m, k), torch.randn(k, n)
    iters = max(int(2e9 / (2 * m * k * n)), 10)
    for _ in range(3):
        a @ b
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(iters):
            a @ b
        rates.append(2 * m * k * n * iters / (time.perf_counter() - t))
    return statistics.median(rates)


def layer_shapes(obs_dim: int, hidden: list[int], out_dim: int) -> list[tuple[int, int]]:
    dims = [obs_dim, *hidden, out_dim]
    return list(zip(dims[:-1], dims[1:]))


def env_seconds_per_step(cfg, iters: int = 2000) -> float:
    env = make_env(cfg.env_id, cfg.num_envs, backend=cfg.env_backend)
    env.reset(seed=0)
    if env.action.kind == "discrete":
        actions = torch.randint(0, env.action.n, (iters, cfg.num_envs))
    else:
        actions = torch.rand(iters, cfg.num_envs, *env.action.shape) * 2 - 1
    t = time.perf_counter()
    for i in range(iters):
        env.step(actions[i])
    dt = time.perf_counter() - t
    env.close()
    return dt / (iters * cfg.num_envs)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--algo", default="ppo")
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--steps", type=int, default=30_000, help="ascent's measured run")
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args()
    torch.set_num_threads(1)
    sets = dict(s.split("=", 1) for s in args.set)
    cfg = make_config(args.algo, args.env, sets)
    probe = make_env(cfg.env_id, 1)
    obs_dim, act_dim = probe.obs_dim, probe.action.param_dim
    probe.close()
    actor = layer_shapes(obs_dim, cfg.hidden_sizes, act_dim)
    critic = layer_shapes(obs_dim, cfg.hidden_sizes, 1)
    macs = sum(i * o for i, o in actor + critic)
    epochs = getattr(cfg, "epochs", 1)
    flops_per_step = 2 * macs + epochs * 6 * macs
    mb = getattr(cfg, "minibatch_size", cfg.num_envs * cfg.num_steps)
    peak = matmul_rate(2048, 2048, 2048)
    shaped = sum(2 * mb * i * o for i, o in actor + critic) / sum(
        2 * mb * i * o / matmul_rate(mb, i, o) for i, o in actor + critic)
    env_s = env_seconds_per_step(cfg)
    limit_peak = 1 / (env_s + flops_per_step / peak)
    limit_shaped = 1 / (env_s + flops_per_step / shaped)
    with tempfile.TemporaryDirectory() as tmp:
        run = ascent.train(args.algo, args.env, steps=args.steps, target=float("inf"), out=Path(tmp) / "r",
                           progress=False, overrides=sets)
    ours = run.steps / run.train_seconds
    cmd = f"python benchmarks/limit.py --algo {args.algo} --env {args.env}" + "".join(f" --set {s}" for s in args.set)
    row = (f"| {args.algo} | {args.env} | {flops_per_step / 1e6:.2f} MFLOP ({epochs} epochs, {macs:,} MAC/sample) "
           f"| {peak / 1e9:.0f} / {shaped / 1e9:.1f} GFLOP/s | {env_s * 1e6:.2f} µs "
           f"| {limit_peak:,.0f} / {limit_shaped:,.0f} | {ours:,.0f} | {ours / limit_peak:.1%} / {ours / limit_shaped:.1%} "
           f"| `{cmd}` |")
    print(row)
    path = Path(__file__).parent / "results" / "limit.md"
    if not path.exists():
        path.write_text("| algo | env | FLOPs per env step | FLOP rate: peak / at these shapes | env cost per step "
                        "| limit steps/s: peak / shapes | ascent steps/s | ascent / limit | command |\n"
                        "|---|---|---|---|---|---|---|---|---|\n")
    with open(path, "a") as f:
        f.write(row + "\n")


if __name__ == "__main__":
    main()
