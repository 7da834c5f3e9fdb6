"""MuJoCo locomotion at 1M steps: ascent's presets beside the published figures, with curves.

    pip install -e ".[bench]"
    python benchmarks/locomotion.py train --algo ppo --env Hopper-v5 --seeds 3 --runs benchmarks/runs/loco
    python benchmarks/locomotion.py sb3 --algo trpo --env Hopper-v5 --runs benchmarks/runs/loco
    python benchmarks/locomotion.py report --runs benchmarks/runs/loco

``train`` runs ``benchmarks/preset_check.py`` (each seed to the preset's 1M-step budget, then 10
deterministic and 10 stochastic evaluation episodes) and keeps the run directories. ``sb3``
trains Stable-Baselines3 (PPO, A2C; sb3-contrib for TRPO) once with the preset's settings for the same budget
(the zoo's, or CleanRL's where the preset names it, mapped by ``mujoco_throughput.zoo_case``; VecNormalize
as the zoo's ``normalize: true``, its reward discount the algorithm's gamma) and evaluates it the
same way (VecNormalize frozen, rewards unnormalised), for the wall-time ratio. ``report``
reads them back: a table of the final deterministic and stochastic evaluation, the last-100
training average and the training wall time (the episodes' clock) per (algorithm, env), mean ± std over seeds, beside the
published figures at 1M steps, appended to benchmarks/results/locomotion.md, and a plot of the training
return (100-episode average) against env steps and against wall time,
benchmarks/results/locomotion.png.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
ENVS = ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Ant-v5"]
# mean ± std at 1M steps as each source publishes it (v3/v4 envs): the SB3 zoo's benchmark table,
# Tianshou's MuJoCo benchmark (best-over-training mean, 10 seeds), CleanRL's ppo_continuous_action
PUBLISHED = {
    ("ppo", "Hopper-v5"): "zoo 2,410 ± 10 · Tianshou 2,609 ± 701 · CleanRL 2,383 ± 272",
    ("ppo", "Walker2d-v5"): "zoo 3,479 ± 822 · Tianshou 3,589 ± 757 · CleanRL 2,288 ± 572",
    ("ppo", "HalfCheetah-v5"): "zoo 5,819 ± 664 · Tianshou 5,784 ± 1,244 · CleanRL 1,443 ± 46",
    ("ppo", "Ant-v5"): "zoo 1,327 ± 452 · Tianshou 3,258 ± 1,079",
    ("trpo", "Hopper-v5"): "zoo 3,618 ± 357",
    ("trpo", "Walker2d-v5"): "zoo 4,933 ± 1,453",
    ("trpo", "HalfCheetah-v5"): "zoo 1,786 ± 69",
    ("trpo", "Ant-v5"): "zoo 4,982 ± 664",
    ("a2c", "Hopper-v5"): "zoo 734 ± 377",
    # Tianshou's REINFORCE ("PG", no baseline) publishes these only after 3M steps; no library
    # publishes REINFORCE with a baseline on MuJoCo
    ("reinforce", "Hopper-v5"): "Tianshou PG 396 (at 3M)",
    ("reinforce", "Walker2d-v5"): "Tianshou PG 412 (at 3M)",
    ("reinforce", "HalfCheetah-v5"): "Tianshou PG 884 (at 3M)",
    ("reinforce", "Ant-v5"): "Tianshou PG 475 (at 3M)",
    ("a2c", "HalfCheetah-v5"): "zoo 3,041 ± 157",
}
# the bar for "≥ published?": each entry's first figure (the zoo's where it publishes one)
ZOO = {key: float(re.search(r"\d[\d,]*", text).group().replace(",", "")) for key, text in PUBLISHED.items()}


def _rows(path: Path) -> dict[str, list[float]]:
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return {k: [float(r[k]) for r in rows if r[k] != ""] for k in (rows[0] if rows else {})}


def train(args: argparse.Namespace) -> None:
    Path(args.runs).mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, str(HERE / "preset_check.py"), args.algo, args.env, "--seeds", str(args.seeds),
           "--first-seed", str(args.first_seed), "--episodes", "10", "--keep", args.runs,
           "--results", str(Path(args.runs) / f"evaluations-{args.algo}-{args.env}-from{args.first_seed}.md")]
    subprocess.run(cmd, check=True)


def sb3(args: argparse.Namespace) -> None:
    from mujoco_throughput import sb3_model, zoo_case
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import VecNormalize

    from ascent.config import make_config

    if args.algo not in ("ppo", "trpo", "a2c"):
        raise SystemExit(f"sb3: ppo, trpo or a2c, not {args.algo}")
    torch.set_num_threads(1)
    overrides = dict(s.split("=", 1) for s in args.set)
    cfg = make_config(args.algo, args.env, overrides)
    num_envs, kwargs, policy_kwargs, normalize, env_kwargs = zoo_case(args.algo, args.env, overrides)
    model = sb3_model(args.algo, args.env, num_envs, policy_kwargs, args.seed, kwargs, normalize, gamma=cfg.gamma,
                      env_kwargs=env_kwargs)
    start = time.perf_counter()
    model.learn(total_timesteps=args.steps or cfg.total_steps)
    seconds = time.perf_counter() - start
    last100 = [float(info["r"]) for info in model.ep_info_buffer]  # Monitor's returns: unnormalised
    eval_env = VecNormalize(make_vec_env(args.env, n_envs=1, seed=args.seed + 1000, env_kwargs=env_kwargs),
                            norm_obs=normalize[0], norm_reward=False, training=False, gamma=cfg.gamma)
    eval_env.obs_rms = model.get_env().obs_rms
    result = {"algo": args.algo, "env": args.env, "seed": args.seed, "steps": model.num_timesteps,
              "seconds": seconds, "last100": statistics.mean(last100) if last100 else None, "overrides": overrides}
    for name, det in (("deterministic", True), ("stochastic", False)):
        mean, std = evaluate_policy(model, eval_env, n_eval_episodes=10, deterministic=det)
        result[name] = [float(mean), float(std)]
    Path(args.runs).mkdir(parents=True, exist_ok=True)
    out = Path(args.runs) / f"sb3-{args.algo}-{args.env}-s{args.seed}.json"
    out.write_text(json.dumps(result, indent=1))
    print(json.dumps(result))


def _sb3_runs(runs: Path) -> dict[tuple[str, str], list[dict]]:
    out: dict[tuple[str, str], list[dict]] = {}
    for p in sorted(runs.glob("sb3-*.json")):
        r = json.loads(p.read_text())
        out.setdefault((r["algo"], r["env"]), []).append(r)
    return out


def _evaluations(runs: Path) -> dict[tuple[str, str, int], tuple[float, float]]:
    """(algo, env, seed) -> (deterministic, stochastic) mean return, from preset_check's tables
    (``evaluations*.md``: seeds run apart, e.g. in parallel, may each have written their own)."""
    out: dict[tuple[str, str, int], tuple[float, float]] = {}
    text = "\n".join(p.read_text() for p in sorted(runs.glob("evaluations*.md")))
    algo = env = ""
    for line in text.splitlines():
        if line.startswith("### "):
            algo, env = line[4:].split()
        elif line.startswith("| ") and line[2].isdigit():
            cells = [c.strip() for c in line.strip("|").split("|")]
            out[(algo, env, int(cells[0]))] = (float(cells[2].split()[0]), float(cells[3].split()[0]))
    return out


def _mean_std(xs: list[float]) -> str:
    if not xs:
        return "—"
    return f"{statistics.mean(xs):,.0f} ± {statistics.stdev(xs) if len(xs) > 1 else 0.0:,.0f}"


def report(args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = Path(args.runs)
    evals = _evaluations(runs)
    sb3_runs = _sb3_runs(runs)
    groups: dict[tuple[str, str], list[Path]] = {}
    for d in sorted(runs.iterdir()):
        if (d / "model.safetensors").exists() and (d / "episodes.csv").exists():  # finished runs only
            info = json.loads((d / "run.json").read_text())
            groups.setdefault((info["algo"], info["env_id"]), []).append(d)
    lines = [f"\n## {time.strftime('%Y-%m-%d')} — 1M env steps per run, presets as shipped\n",
             f"`python benchmarks/locomotion.py report --runs {args.runs}` (runs by `locomotion.py train`)\n",
             "| algo | env | seeds | deterministic eval (10 ep.) | stochastic eval | last-100 training avg "
             "| training min per run | published at 1M | ≥ published? | SB3 at the zoo's settings here: det. eval, "
             "min (ascent's wall time / SB3's) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    # a column per env that has runs, in the benchmark's order (a report of one env: one column)
    envs = {env for _, env in groups}
    shown = [env for env in ENVS if env in envs] + sorted(envs - set(ENVS))
    fig, axes = plt.subplots(2, max(len(shown), 1), figsize=(4.2 * max(len(shown), 1) + 0.8, 7.5), squeeze=False)
    for (algo, env), dirs in sorted(groups.items(), key=lambda kv: (kv[0][0], ENVS.index(kv[0][1])
                                                                      if kv[0][1] in ENVS else 99)):
        seeds = [int(d.name.rsplit("-s", 1)[1]) for d in dirs]
        det = [evals[(algo, env, s)][0] for s in seeds if (algo, env, s) in evals]
        sto = [evals[(algo, env, s)][1] for s in seeds if (algo, env, s) in evals]
        last, walls = [], []
        col = shown.index(env)
        for i, d in enumerate(dirs):
            eps = _rows(d / "episodes.csv")
            ret = np.asarray(eps.get("return", []))
            if len(ret) == 0:
                continue
            avg = np.convolve(ret, np.ones(100) / 100, mode="valid") if len(ret) >= 100 else np.cumsum(ret) / np.arange(1, len(ret) + 1)
            steps = np.asarray(eps["step"])[len(ret) - len(avg):]
            secs = np.asarray(eps["time"])[len(ret) - len(avg):]  # seconds since the run started
            last.append(float(ret[-100:].mean()))
            walls.append(float(eps["time"][-1]) / 60)
            colour = {"ppo": "tab:blue", "trpo": "tab:orange", "a2c": "tab:green"}.get(algo, "tab:red")
            axes[0][col].plot(steps, avg, color=colour, lw=1, alpha=0.8, label=algo.upper() if i == 0 else None)
            axes[1][col].plot(secs / 60, avg, color=colour, lw=1, alpha=0.8, label=algo.upper() if i == 0 else None)
        zoo = ZOO.get((algo, env))
        verdict = "—" if zoo is None or not det else ("yes" if statistics.mean(det) >= zoo else "no")
        theirs = sb3_runs.get((algo, env), [])
        if theirs and walls:
            minutes = statistics.mean(r["seconds"] for r in theirs) / 60
            versus = (f"{_mean_std([r['deterministic'][0] for r in theirs])} ({len(theirs)} seed), {minutes:.1f} min "
                      f"({statistics.mean(walls) / minutes:.2f})")
        else:
            versus = "—"
        lines.append(f"| {algo.upper()} | {env} | {len(dirs)} | {_mean_std(det)} | {_mean_std(sto)} | {_mean_std(last)} "
                     f"| {statistics.mean(walls) if walls else float('nan'):.1f} | {PUBLISHED.get((algo, env), '—')} "
                     f"| {verdict} | {versus} |")
    for col, env in enumerate(shown):
        axes[0][col].set(title=env, xlabel="env steps", ylabel="training return (100-episode average)")
        axes[1][col].set(xlabel="wall minutes", ylabel="training return (100-episode average)")
        for row in (0, 1):
            axes[row][col].grid(alpha=0.3)
            if axes[row][col].has_data():
                axes[row][col].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.figure, dpi=100)
    text = "\n".join(lines) + "\n"
    print(text)
    with open(HERE / "results" / "locomotion.md", "a") as f:  # a dated section per report: earlier runs stay on record
        f.write(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    t = sub.add_parser("train")
    t.add_argument("--algo", required=True)
    t.add_argument("--env", required=True)
    t.add_argument("--seeds", type=int, default=3)
    t.add_argument("--first-seed", type=int, default=0)
    t.add_argument("--runs", default=str(HERE / "runs" / "loco"))
    b = sub.add_parser("sb3")
    b.add_argument("--algo", required=True)
    b.add_argument("--env", required=True)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--steps", type=int, help="default: the preset's budget (1M)")
    b.add_argument("--runs", default=str(HERE / "runs" / "loco"))
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a preset field changed on both sides' terms, as ascent train --set (e.g. log_std_init=0)")
    r = sub.add_parser("report")
    r.add_argument("--runs", default=str(HERE / "runs" / "loco"))
    r.add_argument("--figure", type=Path, default=HERE / "results" / "locomotion.png",
                   help="where the curves go (a report of some runs only: another file, to keep the full figure)")
    args = ap.parse_args()
    {"train": train, "sb3": sb3, "report": report}[args.cmd](args)


if __name__ == "__main__":
    main()
