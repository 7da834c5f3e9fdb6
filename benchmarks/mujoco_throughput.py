"""Training throughput on MuJoCo v5 with Stable-Baselines3's default settings on both sides.

    pip install -e ".[bench]"
    python benchmarks/mujoco_throughput.py --case ppo-hopper --steps 20480 --repeats 2

Each case trains both libraries for the same fixed budget with SB3's *default* hyperparameters
(PPO ``MlpPolicy``: 1 env, 2048 steps, minibatch 64, 10 epochs, 64-64 tanh; A2C: 8 envs, 5
steps, RMSprop; sb3-contrib TRPO defaults), which are also ascent's defaults without a preset.
ascent's number is the wall time of the whole ``ascent.train()`` call (start-up, checkpoint and
plot included), SB3's that of ``learn()``. No target return: both run the whole budget.

In the same process it measures the limit: the env stepping alone, with the same number of
sub-envs stepped in a Python loop, random actions, and a reset at each episode end. Each result
is reported as a ratio to SB3 (same repeat, alternating order) and as a fraction of that limit.
One torch thread for both. The table is appended to benchmarks/results/mujoco_throughput.md.

``--zoo ALGO ENV`` instead compares ascent's shipped MuJoCo preset with SB3 given the same
settings (the zoo's: VecNormalize, network, rollout and minibatch sizes), for the wall-time ratio
of the 1M-step locomotion runs (``benchmarks/locomotion.py``) without training SB3 for 1M steps.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from host import cpu_ticks, stolen_since
from host import describe as describe_host
from throughput import ascent_rate, sb3_rate

CASES = {
    # name: (algo, env, num_envs, ascent overrides beyond its defaults, SB3 policy_kwargs)
    "ppo-hopper": ("ppo", "Hopper-v5", 1, {}, {}),
    "ppo-halfcheetah": ("ppo", "HalfCheetah-v5", 1, {}, {}),
    "ppo-hopper-256relu": ("ppo", "Hopper-v5", 1, {"hidden_sizes": [256, 256], "activation": "relu"},
                           {"net_arch": [256, 256], "activation_fn": torch.nn.ReLU}),
    "trpo-hopper": ("trpo", "Hopper-v5", 1, {}, {}),
    "a2c-hopper": ("a2c", "Hopper-v5", 8, {}, {}),
}


# ascent's field -> SB3's keyword, for --zoo (the preset's values are the zoo's; TRPO's radius and
# damping converted in zoo_case)
SB3_NAMES = {
    "ppo": {"num_steps": "n_steps", "minibatch_size": "batch_size", "gamma": "gamma", "lr": "learning_rate",
            "ent_coef": "ent_coef", "clip_range": "clip_range", "epochs": "n_epochs", "gae_lambda": "gae_lambda",
            "max_grad_norm": "max_grad_norm", "vf_coef": "vf_coef"},
    "trpo": {"num_steps": "n_steps", "minibatch_size": "batch_size", "gamma": "gamma", "lr": "learning_rate",
             "gae_lambda": "gae_lambda", "cg_iters": "cg_max_steps", "cg_damping": "cg_damping",
             "critic_epochs": "n_critic_updates", "max_kl": "target_kl"},
    "a2c": {"num_steps": "n_steps", "gamma": "gamma", "lr": "learning_rate", "ent_coef": "ent_coef",
            "gae_lambda": "gae_lambda", "max_grad_norm": "max_grad_norm", "vf_coef": "vf_coef",
            "normalize_advantages": "normalize_advantage"},
}


def zoo_case(algo: str, env_id: str, overrides: dict[str, Any] | None = None
             ) -> tuple[int, dict, dict, tuple[bool, bool], dict]:
    """(num_envs, SB3 kwargs, SB3 policy_kwargs, VecNormalize (obs, reward), the preset's
    ``[env_kwargs]``, which both sides make the env with) from ascent's shipped preset for (algo, env),
    in SB3's terms: the zoo's values, or CleanRL's where the preset says so
    (a linearly annealed lr is SB3's schedule callable, value clipping its ``clip_range_vf``);
    ``overrides`` as ``ascent train --set`` gives them, on top of the preset."""
    from ascent.config import make_config

    cfg = make_config(algo, env_id, overrides or {})
    kwargs = {sb3: getattr(cfg, ours) for ours, sb3 in SB3_NAMES[algo].items()}
    if algo == "trpo":
        # sb3-contrib's KL (and so its Fisher) is the mean over action dimensions, ascent's their sum
        # (docs/theory/trpo.md): the same step takes d times smaller numbers there
        with gym.make(env_id, **cfg.env_kwargs) as env:
            space = env.action_space
        dims = int(space.shape[0]) if isinstance(space, gym.spaces.Box) else 1
        kwargs["target_kl"] = cfg.max_kl / dims
        kwargs["cg_damping"] = cfg.cg_damping / dims
    if algo == "a2c":
        kwargs["use_rms_prop"] = cfg.optimizer == "rmsprop"  # SB3's RMSprop: alpha 0.99, eps 1e-5, as ascent's
    if getattr(cfg, "anneal_lr", False):
        kwargs["learning_rate"] = lambda remaining, lr=cfg.lr: lr * remaining  # SB3 passes 1 - progress
    if getattr(cfg, "clip_range_vf", 0.0):
        kwargs["clip_range_vf"] = cfg.clip_range_vf
    if cfg.weight_init == "lecun":
        raise SystemExit(f"{env_id}: SB3 has no LeCun initialisation (weight_init='lecun'); use orthogonal or torch")
    act = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[cfg.activation]
    policy_kwargs = {"net_arch": list(cfg.hidden_sizes), "activation_fn": act, "log_std_init": cfg.log_std_init,
                     "ortho_init": cfg.weight_init == "orthogonal"}
    return cfg.num_envs, kwargs, policy_kwargs, (cfg.normalize_obs, cfg.scale_rewards), dict(cfg.env_kwargs)


def env_only(env_id: str, num_envs: int, steps: int, seed: int, env_kwargs: dict | None = None) -> float:
    """Env steps per second of ``num_envs`` sub-envs stepped in a loop with random actions."""
    envs = [gym.make(env_id, **(env_kwargs or {})) for _ in range(num_envs)]
    for i, e in enumerate(envs):
        e.reset(seed=seed + i)
        e.action_space.seed(seed + i)
    actions = [e.action_space.sample() for e in envs]
    start = time.perf_counter()
    for _ in range(steps // num_envs):
        for i, e in enumerate(envs):
            _, _, term, trunc, _ = e.step(actions[i])
            if term or trunc:
                e.reset()
            actions[i] = e.action_space.sample()
    rate = (steps // num_envs) * num_envs / (time.perf_counter() - start)
    for e in envs:
        e.close()
    return rate


def run_ascent(algo: str, env_id: str, num_envs: int, sets: dict, steps: int, seed: int, preset: str | None = None
               ) -> float:
    return ascent_rate(algo, env_id, steps, preset=preset, overrides={"seed": seed, "num_envs": num_envs, **sets})


def sb3_model(algo: str, env_id: str, num_envs: int, policy_kwargs: dict, seed: int, kwargs: dict | None = None,
              normalize: tuple[bool, bool] = (False, False), gamma: float | None = None,
              env_kwargs: dict | None = None) -> Any:
    """An SB3 (sb3-contrib for TRPO) ``MlpPolicy`` model on ``num_envs`` copies of ``env_id``
    (made with ``env_kwargs``, as the preset's ``[env_kwargs]`` gives them), behind ``VecNormalize``
    where ``normalize`` (obs, reward) asks for it (its reward discount ``gamma``, SB3's 0.99 if None)."""
    from stable_baselines3 import A2C, PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    if algo == "trpo":
        from sb3_contrib import TRPO as cls
    else:
        cls = {"ppo": PPO, "a2c": A2C}[algo]
    venv = make_vec_env(env_id, n_envs=num_envs, seed=seed, env_kwargs=env_kwargs)
    if any(normalize):
        venv = VecNormalize(venv, norm_obs=normalize[0], norm_reward=normalize[1],
                            **({} if gamma is None else {"gamma": gamma}))
    return cls("MlpPolicy", venv, seed=seed, verbose=0, device="cpu", policy_kwargs=policy_kwargs or None,
               **(kwargs or {}))


def run_sb3(algo: str, env_id: str, num_envs: int, policy_kwargs: dict, steps: int, seed: int,
            kwargs: dict | None = None, normalize: tuple[bool, bool] = (False, False),
            env_kwargs: dict | None = None) -> float:
    return sb3_rate(sb3_model(algo, env_id, num_envs, policy_kwargs, seed, kwargs, normalize, env_kwargs=env_kwargs),
                    steps)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--case", action="append", choices=sorted(CASES), help="repeatable; default: all")
    ap.add_argument("--steps", type=int, default=20_480, help="env steps per training run")
    ap.add_argument("--repeats", type=int, default=2, help="alternating repeats (seeds) per case")
    ap.add_argument("--zoo", nargs=2, action="append", metavar=("ALGO", "ENV"),
                    help="instead: ascent's shipped preset against SB3 with the same settings (the preset's: the zoo's, "
                         "or CleanRL's where it says so), VecNormalize included; repeatable")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "mujoco_throughput.md"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    ticks = cpu_ticks()
    rows = []
    cases = {f"{a}-{e}-zoo-preset": (a, e) for a, e in args.zoo} if args.zoo else {n: None for n in args.case or CASES}
    for name, zoo in cases.items():
        if zoo is None:
            algo, env_id, n, sets, pk = CASES[name]
            kwargs, normalize, preset, env_kwargs = None, (False, False), None, {}
        else:
            algo, env_id = zoo
            n, kwargs, pk, normalize, env_kwargs = zoo_case(algo, env_id)
            sets, preset = {}, "auto"
        limit, ours, theirs = [], [], []
        for r in range(args.repeats):
            limit.append(env_only(env_id, n, min(args.steps, 10_000), seed=r, env_kwargs=env_kwargs))
            order = ["ascent", "sb3"] if r % 2 == 0 else ["sb3", "ascent"]
            for who in order:
                rate = (run_ascent(algo, env_id, n, sets, args.steps, r, preset) if who == "ascent"
                        else run_sb3(algo, env_id, n, pk, args.steps, r, kwargs, normalize, env_kwargs))
                (ours if who == "ascent" else theirs).append(rate)
                print(f"{name} repeat {r}: {who} {rate:,.0f} steps/s (env only {limit[-1]:,.0f})", flush=True)
        ratio = [a / b for a, b in zip(ours, theirs)]
        frac = [a / lim for a, lim in zip(ours, limit)]
        rows.append((name, statistics.median(limit), statistics.median(theirs), statistics.median(ours),
                     statistics.median(ratio), min(ratio), max(ratio), statistics.median(frac)))
    lines = [f"\n## {time.strftime('%Y-%m-%d %H:%M')} — {args.steps:,} steps, {args.repeats} repeats, "
             f"torch {torch.__version__}, one thread, {describe_host()}{stolen_since(ticks)}\n",
             "| case | env only (steps/s) | SB3 | ascent | ascent / SB3 (min–max) | ascent / env only |",
             "|---|---|---|---|---|---|"]
    for name, lim, sb3, ours_, ratio, lo, hi, frac in rows:
        lines.append(f"| {name} | {lim:,.0f} | {sb3:,.0f} | {ours_:,.0f} | {ratio:.2f}× ({lo:.2f}–{hi:.2f}) "
                     f"| {frac:.0%} |")
    text = "\n".join(lines) + "\n"
    print(text)
    with open(args.out, "a") as f:
        f.write(text)


if __name__ == "__main__":
    main()
