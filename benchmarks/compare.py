"""ascent against Stable-Baselines3 (zoo hyperparameters), same run, alternating per seed.

    pip install -e ".[bench]"
    python benchmarks/compare.py --algo ppo --env CartPole-v1 --seeds 5
    python benchmarks/compare.py --algo ppo --env CartPole-v1 --seeds 5 --identical

Protocol (both libraries): one run over the whole budget; after each chunk of env steps evaluate
20 episodes with the stochastic policy on a separate env; "solved" at mean >= 475 (CartPole-v1)
or >= -200 (Pendulum-v1). Reported: env steps and training wall time at the first solve
(evaluation excluded) and training steps/s. SB3 runs one ``learn()`` with a callback that pauses
the clock to evaluate; ascent one ``train()`` with ``eval_every`` (the loop pauses its clock to
evaluate), so both schedules see the true budget. (Before 2026-12-18 ascent's side stopped and
resumed its run at every chunk, which charged 20 start-ups to its training time: 12-17% of its
steps/s on A2C CartPole.)
``--identical`` gives ascent the zoo's own settings for a pure implementation-speed ratio, with
Gymnasium's envs (``--env-backend gymnasium``, the default) or ascent's native batched env of the
same dynamics (``--env-backend torch``); without it ascent uses its presets. One torch thread each.
The table is appended to benchmarks/results/compare.md; each seed's evaluation curve (return
against training seconds and against env steps, both libraries) goes to
benchmarks/results/compare-ALGO-ENV[-identical[-torch]].png.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

import ascent  # noqa: F401  (imported before SB3 so both use one torch thread setting)

sys.path.insert(0, str(Path(__file__).resolve().parent))
from host import describe as describe_host  # noqa: E402

THRESHOLD = {"CartPole-v1": 475.0, "Pendulum-v1": -200.0}
BUDGET = {"CartPole-v1": 100_000, "Pendulum-v1": 100_000}
CHUNK = {"ppo": 2048, "a2c": 5000, "trpo": 4096}


def lin(v: float):
    return lambda progress_remaining: progress_remaining * v


def zoo(algo: str, env: str) -> tuple[Any, int, dict]:
    """(class, n_envs, kwargs) from rl-baselines3-zoo's hyperparams/<algo>.yml."""
    from stable_baselines3 import A2C, PPO

    if (algo, env) == ("ppo", "CartPole-v1"):
        return PPO, 8, dict(n_steps=32, batch_size=256, gae_lambda=0.8, gamma=0.98, n_epochs=20, ent_coef=0.0,
                            learning_rate=lin(0.001), clip_range=lin(0.2))
    if (algo, env) == ("ppo", "Pendulum-v1"):
        return PPO, 4, dict(n_steps=1024, gae_lambda=0.95, gamma=0.9, n_epochs=10, ent_coef=0.0, learning_rate=1e-3,
                            clip_range=0.2, use_sde=True, sde_sample_freq=4)
    if (algo, env) == ("a2c", "CartPole-v1"):
        return A2C, 8, dict(ent_coef=0.0)
    if (algo, env) == ("trpo", "CartPole-v1"):
        from sb3_contrib import TRPO

        return TRPO, 2, dict(n_steps=512, batch_size=512, cg_damping=1e-3, gae_lambda=0.98, gamma=0.99,
                             learning_rate=1e-3, n_critic_updates=20)
    raise SystemExit(f"no zoo settings here for {algo} on {env}")


def evaluate_sb3(model: Any, env_id: str, episodes: int = 20, seed: int = 10_000) -> float:
    env = gym.make(env_id)
    returns = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        done, total = False, 0.0
        while not done:
            action, _ = model.predict(obs, deterministic=False)
            obs, r, term, trunc, _ = env.step(action)
            total += float(r)
            done = term or trunc
        returns.append(total)
    env.close()
    return float(np.mean(returns))


def run_sb3(algo: str, env_id: str, seed: int, budget: int, chunk: int, threshold: float) -> dict:
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    cls, n_envs, kwargs = zoo(algo, env_id)
    venv = make_vec_env(env_id, n_envs=n_envs, seed=seed)
    model = cls("MlpPolicy", venv, seed=seed, verbose=0, device="cpu", **kwargs)
    state: dict[str, Any] = {"eval_time": 0.0, "next": chunk, "solved": None, "evals": []}

    class Chunks(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps < state["next"]:
                return True
            state["next"] += chunk
            t = time.perf_counter()
            trained = t - start - state["eval_time"]  # training seconds so far, evaluations excluded
            score = evaluate_sb3(self.model, env_id)
            state["eval_time"] += time.perf_counter() - t
            state["evals"].append((self.num_timesteps, trained, score))
            if score >= threshold:
                state["solved"] = (self.num_timesteps, trained)
                return False
            return True

    start = time.perf_counter()
    model.learn(total_timesteps=budget, callback=Chunks())
    train = time.perf_counter() - start - state["eval_time"]
    solved = state["solved"]
    return {"solved": solved is not None, "steps": solved[0] if solved else None,
            "seconds": solved[1] if solved else None, "sps": model.num_timesteps / train, "evals": state["evals"]}


# The zoo's settings in ascent's field names, for --identical.
IDENTICAL = {
    ("ppo", "CartPole-v1"): dict(num_envs=8, num_steps=32, minibatch_size=256, gae_lambda=0.8, gamma=0.98, epochs=20,
                                 ent_coef=0.0, lr=0.001, anneal_lr=True, clip_range=0.2, anneal_clip=True,
                                 hidden_sizes=[64, 64]),
    ("a2c", "CartPole-v1"): dict(num_envs=8, num_steps=5, ent_coef=0.0, lr=0.0007, optimizer="rmsprop"),
    ("trpo", "CartPole-v1"): dict(num_envs=2, num_steps=512, minibatch_size=512, cg_damping=0.001, gae_lambda=0.98,
                                  gamma=0.99, lr=0.001, critic_epochs=20, cg_iters=15),
}


def run_ascent(algo: str, env_id: str, seed: int, budget: int, chunk: int, threshold: float, identical: bool,
               env_backend: str) -> dict:
    from learning_bars import solve

    sets = {"env_backend": env_backend, **IDENTICAL.get((algo, env_id), {})} if identical else {}
    return solve(algo, env_id, seed, budget, chunk, threshold, sets)


def plot(res: dict[str, list[dict]], threshold: float, title: str, path: Path) -> None:
    """Each seed's evaluation return against training seconds and env steps, both libraries."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for (name, rows), color in zip(res.items(), ("tab:gray", "tab:blue")):
        for i, row in enumerate(rows):
            steps, seconds, scores = zip(*row["evals"]) if row["evals"] else ((), (), ())
            for ax, x in zip(axes, (seconds, steps)):
                ax.plot(x, scores, color=color, alpha=0.8, lw=1.2, marker=".", label=name if i == 0 else None)
    for ax, label in zip(axes, ("training seconds (evaluation excluded)", "env steps")):
        ax.axhline(threshold, color="k", ls="--", lw=0.8)
        ax.set_xlabel(label)
        ax.set_ylabel("mean return, 20 stochastic episodes")
        ax.grid(alpha=0.3)
    axes[0].set_xscale("log")
    axes[0].legend()
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def summary(rows: list[dict], key: str) -> str:
    vals = [r[key] for r in rows if r[key] is not None]
    if not vals:
        return "—"
    return f"{statistics.median(vals):,.1f} ({min(vals):,.1f}–{max(vals):,.1f})"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--algo", required=True)
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--identical", action="store_true")
    ap.add_argument("--env-backend", choices=("gymnasium", "torch"), default="gymnasium",
                    help="ascent's env implementation under --identical")
    args = ap.parse_args()
    torch.set_num_threads(1)
    budget, chunk, thr = BUDGET[args.env], CHUNK[args.algo], THRESHOLD[args.env]
    res: dict[str, list[dict]] = {"SB3 zoo": [], "ascent": []}
    for seed in range(args.seeds):
        res["SB3 zoo"].append(run_sb3(args.algo, args.env, seed, budget, chunk, thr))
        res["ascent"].append(run_ascent(args.algo, args.env, seed, budget, chunk, thr, args.identical,
                                         args.env_backend))
        print(f"seed {seed}: SB3 {res['SB3 zoo'][-1]}  ascent {res['ascent'][-1]}", flush=True)
    mode = "each at its best (ascent preset vs SB3 zoo)"
    if args.identical:
        mode = ("identical hyperparameters" if args.env_backend == "gymnasium" else
                "identical hyperparameters, ascent on its native env (Gymnasium's dynamics)")
    lines = [f"**{args.algo.upper()} on {args.env}, {mode}** — "
             f"`python benchmarks/compare.py --algo {args.algo} --env {args.env} --seeds {args.seeds}"
             f"{' --identical' if args.identical else ''}"
             f"{' --env-backend torch' if args.identical and args.env_backend == 'torch' else ''}`", "",
             f"{time.strftime('%Y-%m-%d %H:%M')}, {describe_host()}", "",
             "| library | solved | env steps at solve, median (min–max) | train s at solve, median (min–max) "
             "| training steps/s, median |", "|---|---|---|---|---|"]
    for name, rows in res.items():
        lines.append(f"| {name} | {sum(r['solved'] for r in rows)}/{len(rows)} | {summary(rows, 'steps')} "
                     f"| {summary(rows, 'seconds')} | {statistics.median(r['sps'] for r in rows):,.0f} |")
    sps = statistics.median(r["sps"] for r in res["ascent"]) / statistics.median(r["sps"] for r in res["SB3 zoo"])
    a = [r["seconds"] for r in res["ascent"] if r["seconds"]]
    b = [r["seconds"] for r in res["SB3 zoo"] if r["seconds"]]
    lines.append("")
    lines.append(f"Training steps/s ratio ascent / SB3: **{sps:.2f}×**" +
                 (f"; time-to-solve ratio SB3 / ascent (medians): **{statistics.median(b) / statistics.median(a):.2f}×**"
                  if a and b else ""))
    name = f"compare-{args.algo}-{args.env}" + ("-identical" if args.identical else "") + (
        "-torch" if args.identical and args.env_backend == "torch" else "")
    figure = Path(__file__).parent / "results" / f"{name}.png"
    plot(res, thr, f"{args.algo.upper()} on {args.env}, {mode}", figure)
    lines.append(f"\nEvaluation curves: `benchmarks/results/{figure.name}`")
    text = "\n".join(lines) + "\n"
    print(text)
    with open(Path(__file__).parent / "results" / "compare.md", "a") as f:
        f.write(text + "\n")


if __name__ == "__main__":
    main()
