"""Collection throughput: Ray workers against the local backend, same total envs, a slow env.

    python benchmarks/ray_throughput.py --workers 2 --envs 8 --delay 0.001

``ascent/SlowCartPole-v1`` sleeps ``delay`` seconds a step, standing in for an expensive
simulator. Both backends collect ``--steps`` steps of every env per iteration under the same
policy; the Ray time includes the weight broadcast and the transfer of the results. Also
measures what the scaling model in docs/scaling.md needs: per-worker collection time, the
broadcast, the result overhead and one PPO update on the batch. Writes results/ray_throughput.md.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import gymnasium as gym
import torch

from ascent.algos import ALGORITHMS
from ascent.build import build_policy
from ascent.config import make_config
from ascent.distributed.ray_collector import RayCollector, init_ray
from ascent.envs import make_env
from ascent.rollout import Collector, add_values


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--envs", type=int, default=8)
    ap.add_argument("--steps", type=int, default=64)
    ap.add_argument("--delay", type=float, default=0.001)
    ap.add_argument("--iters", type=int, default=6)
    args = ap.parse_args()
    torch.set_num_threads(1)
    gym.register("SlowCartPoleBench-v1", entry_point="ascent.envs.toy:SlowCartPole", max_episode_steps=500,
                 kwargs={"delay": args.delay})
    import ascent.envs  # noqa: F401  (registers ascent/SlowCartPole-v1 for the workers)

    cfg = make_config("ppo", "ascent/SlowCartPole-v1", {"num_envs": args.envs, "num_steps": args.steps,
                                                        "minibatch_size": args.envs * args.steps // 4,
                                                        "epochs": 4}, preset=None)
    env = make_env(cfg.env_id, args.envs)
    torch.manual_seed(0)
    policy = build_policy(cfg, env.obs_dim, env.action)
    local = Collector(env, policy, seed=0, gamma=cfg.gamma)
    local.collect(args.steps)
    t_local = []
    for _ in range(args.iters):
        t = time.perf_counter()
        ro = local.collect(args.steps)
        t_local.append(time.perf_counter() - t)
    algo = ALGORITHMS["ppo"]
    opts = algo.make_optimizers(policy, cfg)
    t = time.perf_counter()
    algo.update(policy, opts, algo.estimate(add_values(policy, ro), cfg), cfg, 0.0)
    t_update = time.perf_counter() - t
    env.close()

    ray = init_ray(num_cpus=max(2, args.workers))
    remote = RayCollector(cfg, policy, workers=args.workers)
    remote.collect(args.steps)
    t_ray, t_worker, t_bcast = [], [], []
    for _ in range(args.iters):
        t = time.perf_counter()
        remote.collect(args.steps)
        t_ray.append(time.perf_counter() - t)
        t_worker.append(max(remote.last_seconds))
        t_bcast.append(remote.broadcast_seconds)
    remote.close()
    ray.shutdown()

    n = args.envs * args.steps
    loc, rem = statistics.median(t_local), statistics.median(t_ray)
    work, bcast = statistics.median(t_worker), statistics.median(t_bcast)
    overhead = rem - work
    text = (f"Command: `python benchmarks/ray_throughput.py --workers {args.workers} --envs {args.envs} "
            f"--delay {args.delay}`\n\n"
            "| backend | s per iteration (median of {it}) | transitions/s |\n|---|---|---|\n"
            f"| local, {args.envs} envs (SyncVectorEnv) | {loc:.3f} | {n / loc:,.0f} |\n"
            f"| Ray, {args.workers} workers × {args.envs // args.workers} envs | {rem:.3f} | {n / rem:,.0f} |\n\n"
            f"Ray / local throughput: **{loc / rem:.2f}×**. Scaling-model inputs: slowest worker's collection "
            f"{work:.3f} s, weight broadcast {bcast * 1e3:.2f} ms, total Ray overhead per iteration (broadcast, "
            f"scheduling, result transfer) {overhead * 1e3:.1f} ms, one PPO update on the {n}-transition batch "
            f"(4 epochs × 4 minibatches) {t_update:.3f} s.\n").replace("{it}", str(args.iters))
    print(text)
    (Path(__file__).parent / "results" / "ray_throughput.md").write_text(text)


if __name__ == "__main__":
    main()
