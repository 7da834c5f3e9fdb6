"""``ascent train|eval|plot|config``: a thin layer over the Python API.

User mistakes print one line (``error: ...``) and exit with status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import atexit
import io
import json
import os
import sys
import threading
from pathlib import Path
from typing import Any

from ascent import rundir
from ascent.errors import AscentError
from ascent.logging import counted

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise AscentError(f"{message} (see: {self.prog} --help)")


def _parse_sets(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise AscentError(f"--set expects key=value, got {item!r} (e.g. --set lr=3e-4)")
        key, value = item.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def _toml_or_str(value: str) -> object:
    """An --env-kwargs value: a TOML value (number, bool, list, quoted string), else the text itself."""
    import tomllib

    try:
        return tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return value


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="ascent", description="Policy-gradient RL: REINFORCE, A2C, PPO, TRPO on Gymnasium envs.")
    from ascent import __version__

    p.add_argument("--version", action="version", version=f"ascent {__version__}")
    sub = p.add_subparsers(dest="command", parser_class=_Parser)

    t = sub.add_parser("train", help="train an agent; writes a run directory")
    t.add_argument("algo", nargs="?", help="reinforce | a2c | ppo | trpo; for text:TASK envs: grpo | rloo | "
                   "reinforce | reinforce_ma | reinforce_value")
    t.add_argument("env_id", nargs="?", help="Gymnasium id, e.g. CartPole-v1, 'module:EnvName-v0', or text:addition / "
                   "text:addition3 / text:reverse (addition-partial, reverse-partial: a partial-credit reward)")
    t.add_argument("--seed", type=int)
    budget = t.add_mutually_exclusive_group()
    budget.add_argument("--steps", type=int, help="env-step budget")
    budget.add_argument("--episodes", type=int, help="episode budget")
    t.add_argument("--target", help="stop when the 100-episode average reaches it: a number, 'none' (train to the "
                   "budget) or 'auto' (default: the env's registered threshold)")
    t.add_argument("--out", help="run directory (default: runs/ALGO-ENV-sSEED-TIME)")
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config field; repeatable")
    t.add_argument("--env-kwargs", action="append", default=[], metavar="KEY=VALUE",
                   help="keyword argument for gym.make (env parameters); repeatable; recorded in config.toml")
    t.add_argument("--config", help="TOML file of config fields (a run's config.toml reruns it)")
    t.add_argument("--preset", default="auto", help="'auto' (the preset for ALGO-ENV if any), 'none', or a TOML path")
    t.add_argument("--device", choices=["cpu", "cuda", "auto"])
    t.add_argument("--force", action="store_true", help="replace a non-empty run directory")
    t.add_argument("--resume", metavar="RUN_DIR", help="continue a run from its last checkpoint")
    t.add_argument("--quiet", action="store_true", help="no progress line")
    t.add_argument("--tensorboard", action="store_true", help="also write TensorBoard event files (RUN_DIR/tb)")
    t.add_argument("--wandb", action="store_true",
                   help="also log to Weights & Biases (RUN_DIR/wandb; WANDB_MODE=offline keeps it on disk)")
    t.add_argument("--diagnose-every", type=int, metavar="N",
                   help="record gradient diagnostics every N updates (diagnostics.csv/.png in the run directory)")
    t.add_argument("--backend", choices=["local", "ray"], help="where rollouts are collected (default local)")
    t.add_argument("--workers", type=int, help="Ray rollout workers (with --backend ray)")
    t.add_argument("--ray-address", help="join this Ray cluster ('auto' or host:port); default: start one here")
    t.add_argument("--seeds", type=int, metavar="K",
                   help="train K seeds (0 to K-1, or from --seed S), one ordinary run each in OUT/seed_k, in parallel "
                   "processes (with --resume OUT: continue them all)")

    e = sub.add_parser("eval", help="evaluate a trained run")
    e.add_argument("run_dir", help="a run directory (or RUN/best_model); a multi-seed run's evaluates every seed")
    e.add_argument("--episodes", type=int, default=None,
                   help="episodes to run (default 20); for a text run, held-out prompts (default 200)")
    e.add_argument("--deterministic", action="store_true", help="take the mode, not a sample")
    e.add_argument("--seed", type=int, default=10_000)
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.add_argument("--video", metavar="DIR", help="record MP4s of the episodes into DIR (deterministic unless --stochastic)")
    e.add_argument("--stochastic", action="store_true", help="with --video: sample actions; for a text run: sample "
                   "completions instead of the greedy ones")
    e.add_argument("--frames", metavar="PNG", help="save a strip of rendered frames of one episode")

    pl = sub.add_parser("plot", help="plot and overlay runs")
    pl.add_argument("run_dirs", nargs="+")
    pl.add_argument("-o", "--output", help="image file (default: RUN_DIR/curves.png for one run; for several, "
                    "FIRST_RUN-compare.png beside the first run)")
    pl.add_argument("--x", choices=["episodes", "steps"], default="episodes", help="the x axis")

    d = sub.add_parser("diagnose", help="variance, SNR and bias of the policy-gradient estimators",
                       description="ascent diagnose RUN_DIR  |  ascent diagnose ALGO ENV_ID [--steps N --points P]  |  "
                                   "ascent diagnose text:TASK (the sequence estimators at one warmed-up policy)")
    d.add_argument("target", nargs="+", help="RUN_DIR, or ALGO ENV_ID to train briefly and diagnose along the way")
    # the defaults are filled in by form (_diagnose), so that a flag the form ignores is refused
    d.add_argument("--seed", type=int, help="the run's seed (ALGO ENV_ID and text:TASK forms; default 0)")
    d.add_argument("--steps", type=int, help="training budget (ALGO ENV_ID form; default 20,000)")
    d.add_argument("--points", type=int, help="diagnoses along the training (ALGO ENV_ID form; default 4)")
    d.add_argument("--batches", type=int, default=20)
    d.add_argument("--episodes", type=int, help="episodes per batch (RUN_DIR and ALGO ENV_ID forms; default 8)")
    d.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config field (ALGO ENV_ID form), or warmup_steps / model_path (text:TASK form)")
    d.add_argument("--env-kwargs", action="append", default=[], metavar="KEY=VALUE",
                   help="argument to gym.make (ALGO ENV_ID form; a run directory keeps its own)")
    d.add_argument("--out", help="directory for diagnostics.csv/.png (default: the run directory)")

    sw = sub.add_parser("sweep", help="a grid of configs over K seeds; one run directory per trial, a report")
    sw.add_argument("algo")
    sw.add_argument("env_id")
    sw.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...", help="repeatable")
    sw.add_argument("--seeds", type=int, default=3)
    sw.add_argument("--steps", type=int, help="env-step budget per trial")
    sw.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="fixed config fields")
    sw.add_argument("--env-kwargs", action="append", default=[], metavar="KEY=VALUE",
                    help="keyword argument for gym.make, in every trial; repeatable")
    sw.add_argument("--backend", choices=["local", "ray"], default="local", help="'ray': trials as parallel Ray tasks")
    sw.add_argument("--ray-address", default="")
    sw.add_argument("--out", required=True, help="sweep directory")

    tu = sub.add_parser("tune", help="hyperparameter search on Optuna (TPE, median pruning); writes best.toml")
    tu.add_argument("algo")
    tu.add_argument("env_id")
    tu.add_argument("--trials", type=int, default=20)
    tu.add_argument("--space", help="TOML search space (default: ascent.tune.SPACES[ALGO])")
    tu.add_argument("--seeds", type=int, default=1, help="seeds per trial")
    tu.add_argument("--steps", type=int, help="env steps per trial and seed (default: the config's budget)")
    tu.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config field fixed in every trial (and written into best.toml); repeatable")
    tu.add_argument("--env-kwargs", action="append", default=[], metavar="KEY=VALUE",
                    help="keyword argument for gym.make, in every trial; repeatable")
    tu.add_argument("--backend", choices=["local", "ray"], default="local",
                    help="'ray': trials in parallel as Ray tasks (no pruning)")
    tu.add_argument("--ray-address", default="")
    tu.add_argument("--out", required=True, help="tune directory")

    x = sub.add_parser("export", help="export a trained policy (ONNX or TorchScript) with its normaliser")
    x.add_argument("run_dir")
    x.add_argument("--format", choices=["onnx", "torchscript"], default="onnx")
    x.add_argument("-o", "--output", required=True, help="file to write")
    x.add_argument("--distribution", action="store_true", help="output logits / (mean, log_std), not the action")

    r = sub.add_parser("report", help="IQM/median with bootstrap CIs, probability of improvement, curves")
    r.add_argument("run_dirs", nargs="+", help="run directories, or directories holding them (multi-seed, sweeps)")
    r.add_argument("--group-by", choices=["path", "algo", "env"], default="path",
                   help="'path': one group per argument; 'algo': by each run's algorithm; 'env': by algorithm "
                   "and env (the only grouping that accepts runs of different envs)")
    r.add_argument("-o", "--output", help="directory for report.md/.csv/.png (default: the first argument)")
    r.add_argument("--metric", choices=["train", "eval"], default="train",
                   help="'train': each run's last 100 training episodes; 'eval': its last evaluation, with curves "
                   "over its evaluations (runs trained with --set eval_every=N)")

    c = sub.add_parser("config", help="list an algorithm's config fields and defaults, or the config a run on ENV uses")
    c.add_argument("algo", help="reinforce | a2c | ppo | trpo, or a text estimator: grpo | rloo | reinforce_ma | "
                   "reinforce_value")
    c.add_argument("env_id", nargs="?", help="an env: print the config ascent train ALGO ENV would run (its preset "
                   "applied) as a file for --config")
    c.add_argument("--text", action="store_true", help="the text estimator's fields (for reinforce)")
    return p


def _env_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """--env-kwargs KEY=VALUE ..., each value a TOML literal where it is one (else the string)."""
    return {k: _toml_or_str(v) for k, v in _parse_sets(args.env_kwargs).items()}


def _fixed_fields(args: argparse.Namespace) -> dict[str, Any]:
    """A sweep's or a search's fixed fields: its --set fields, and its --env-kwargs as env_kwargs."""
    fields: dict[str, Any] = dict(_parse_sets(args.set))
    env_kwargs = _env_kwargs(args)
    if env_kwargs:
        fields["env_kwargs"] = env_kwargs
    return fields


def _train(args: argparse.Namespace) -> int:
    import ascent

    if args.resume is None and (args.algo is None or args.env_id is None):
        raise AscentError("train needs ALGO and ENV_ID, e.g. ascent train ppo CartPole-v1 (or --resume RUN_DIR)")
    if args.env_id is not None and args.env_id.startswith("text:"):
        return _train_text(args)
    if args.resume is not None and args.algo is None:
        from ascent.text.train import is_text_multi_seed, is_text_run

        if (args.seeds is None and is_text_run(args.resume)) or is_text_multi_seed(args.resume):
            return _resume_text(args)
    preset: Any = None if args.preset == "none" else args.preset
    if preset not in (None, "auto") and not Path(preset).is_file():
        raise AscentError(f"preset file {preset} not found; give a TOML path, 'auto' or 'none'")
    sets = _parse_sets(args.set)
    env_kwargs = _env_kwargs(args) or None
    for key, value in (("backend", args.backend), ("workers", args.workers), ("ray_address", args.ray_address),
                       ("diagnose_every", args.diagnose_every), ("tensorboard", "true" if args.tensorboard else None),
                       ("wandb", "true" if args.wandb else None)):
        if value is not None:
            sets[key] = str(value) if key != "ray_address" else value
    if args.seeds is None and args.resume is not None and (seeded := rundir.seed_dirs(args.resume)) is not None:
        args.seeds = len(seeded)  # a multi-seed run resumes whole
    if args.seeds is not None:
        if args.seeds < 1:
            raise AscentError(f"--seeds {args.seeds} must be at least 1")
        if args.resume is None and args.out is None:
            raise AscentError("--seeds needs --out DIR (one run directory per seed is written there)")
        # a resume is given every flag too, so that it refuses new settings as a single run's does
        multi = ascent.train(args.algo or "", args.env_id, seeds=args.seeds, seed=args.seed, steps=args.steps,
                             episodes=args.episodes, target="auto" if args.target is None else args.target,
                             out=args.out, overrides=sets, env_kwargs=env_kwargs, config=args.config, preset=preset,
                             device=args.device, force=args.force, resume=args.resume, progress=not args.quiet)
        print(multi)
        print(f"curves of every seed: {multi.run_dir / 'curves.png'} (one seed's: ascent plot {multi.seed_dirs[0]})")
        return 0
    settings: dict[str, Any] = {"seed": args.seed, "steps": args.steps, "episodes": args.episodes,
                                "target": "auto" if args.target is None else args.target, "config": args.config,
                                "preset": preset, "device": args.device}
    if args.resume is None:
        from ascent.config import fresh_config

        # the settings are checked before the trainer loads torch: a mistyped --set answers at once
        fresh_config(args.algo, args.env_id, overrides={**sets, **({"env_kwargs": env_kwargs} if env_kwargs else {})},
                     **settings)
    result = ascent.train(args.algo or "", args.env_id, out=args.out, overrides=sets, env_kwargs=env_kwargs,
                          force=args.force, resume=args.resume, progress=not args.quiet, on_signal="return",
                          **settings)
    print(result)
    print(f"curves: {result.run_dir / 'curves.png'}")
    best = result.run_dir / "best_model.json"
    if best.exists():  # eval_every
        chosen = json.loads(best.read_text())["evaluation"]
        print(f"best evaluation: {chosen['mean_return']:.1f} at step {chosen['step']:,}; its policy is "
              f"{best.with_suffix('')} (ascent eval {best.with_suffix('')})")
    from ascent.stopping import stopping_signal

    return 130 if stopping_signal(result.stop_reason) is not None else 0


def _train_text(args: argparse.Namespace) -> int:
    """``ascent train ESTIMATOR text:TASK``: a sequence estimator on a text task (``--steps`` is
    the number of updates, ``--set`` sets ``ascent.text.TextConfig`` fields)."""
    from ascent.text import ESTIMATORS, TextConfig, train_text

    if args.algo not in ESTIMATORS:
        raise AscentError(f"text tasks train with one of {', '.join(ESTIMATORS)}, not {args.algo!r}")
    if args.resume:
        raise AscentError(f"resume a text run with: ascent train --resume {args.resume} [--steps N]")
    # every flag a text run cannot honour is refused, not dropped
    unsupported = [flag for flag, value in (
        ("--episodes", args.episodes), ("--backend", args.backend),
        ("--workers", args.workers), ("--ray-address", args.ray_address), ("--env-kwargs", args.env_kwargs),
        ("--config", args.config), ("--preset", args.preset != "auto"), ("--device", args.device not in (None, "cpu")),
        ("--target", args.target), ("--tensorboard", args.tensorboard), ("--wandb", args.wandb),
        ("--diagnose-every", args.diagnose_every)) if value]
    if unsupported:
        raise AscentError(f"{', '.join(unsupported)}: not for text tasks yet; train without it (text settings are "
                          "--set fields of ascent.text.TextConfig; --set stop_at_accuracy=X stops at a held-out "
                          "accuracy)")
    sets = {k: _toml_or_str(v) for k, v in _parse_sets(args.set).items()}
    if args.steps is not None:
        sets["updates"] = args.steps
    if args.seed is not None:
        sets["seed"] = args.seed
    cfg = TextConfig.for_estimator(args.algo, task=args.env_id.split(":", 1)[1], **sets)
    if args.seeds is not None:
        from ascent.text.train import train_text_seeds

        if args.seeds < 1:
            raise AscentError(f"--seeds {args.seeds} must be at least 1")
        if args.out is None:
            raise AscentError("--seeds needs --out DIR (one run directory per seed is written there)")
        results = train_text_seeds(cfg, list(range(cfg.seed, cfg.seed + args.seeds)), args.out,
                                   progress=not args.quiet, force=args.force)
        for result in results:
            print(f"{args.algo} on {args.env_id}: {_text_summary(result)}")
        print(f"compare the seeds: ascent report {args.out}; their curves: ascent plot {args.out}")
        return 0
    out = Path(args.out or f"runs/{args.algo}-{cfg.task}-s{cfg.seed}")
    result = train_text(cfg, out, progress=not args.quiet, force=args.force)
    print(f"{args.algo} on {args.env_id}: {_text_summary(result)}")
    return 0


def _resume_text(args: argparse.Namespace) -> int:
    from ascent.text.train import is_text_multi_seed, resume_text, resume_text_seeds

    others = [flag for flag, value in (("--episodes", args.episodes), ("--set", args.set), ("--seed", args.seed),
                                       ("--out", args.out), ("--force", args.force)) if value]
    if others:
        raise AscentError(f"--resume continues a text run as it was configured; it takes --steps (a new budget of "
                          f"updates), not {', '.join(others)}")
    if is_text_multi_seed(args.resume):
        results = resume_text_seeds(args.resume, updates=args.steps, progress=not args.quiet)
    else:
        results = [resume_text(args.resume, updates=args.steps, progress=not args.quiet)]
    for result in results:
        print(_text_summary(result))
    return 0


def _text_summary(result: dict[str, Any]) -> str:
    return (f"held-out exact match {result['accuracy_before']:.1%} -> {result['accuracy']:.1%} in "
            f"{counted(result['updates'], 'update')} ({result['seconds']:.1f} s); run directory {result['run_dir']}")


def _eval(args: argparse.Namespace) -> int:
    from ascent.evaluate import evaluate
    from ascent.text.train import is_text_run

    if args.deterministic and args.stochastic:
        raise AscentError("--deterministic and --stochastic: give one (an eval is stochastic unless --deterministic; "
                          "a video deterministic unless --stochastic)")
    if args.json and (args.video or args.frames):
        raise AscentError(f"--json prints an evaluation's numbers; {'--video' if args.video else '--frames'} records "
                          "files instead: give one or the other")
    if is_text_run(args.run_dir):
        return _eval_text(args)
    from ascent.text.train import is_text_multi_seed

    if is_text_multi_seed(args.run_dir):
        raise AscentError(f"{args.run_dir} is a multi-seed text run; evaluate one seed's run: "
                          f"ascent eval {Path(args.run_dir) / 'seed_0'}")
    args.episodes = 20 if args.episodes is None else args.episodes
    if args.episodes < 1:
        raise AscentError(f"--episodes {args.episodes} must be at least 1")
    if args.video or args.frames:
        from ascent.evaluate import frame_strip, record_video

        if args.video:
            for path in record_video(args.run_dir, args.video, args.episodes, deterministic=not args.stochastic,
                                     seed=args.seed):
                print(path)
        if args.frames:
            print(frame_strip(args.run_dir, args.frames, seed=args.seed))
        return 0
    seeded = rundir.seed_dirs(Path(args.run_dir))
    if seeded is not None and not (Path(args.run_dir) / "model.safetensors").exists():
        return _eval_seeds(args, seeded)
    report = evaluate(args.run_dir, episodes=args.episodes, deterministic=args.deterministic, seed=args.seed)
    if args.json:
        print(json.dumps(report))
    else:
        kind = "deterministic" if args.deterministic else "stochastic"
        print(f"{report['env_id']}: mean return {report['mean_return']:.2f} ± {report['std_return']:.2f} "
              f"over {counted(report['episodes'], kind + ' episode')}")
    return 0


def _eval_seeds(args: argparse.Namespace, seeded: list[Path]) -> int:
    """``ascent eval OUT`` of a multi-seed run: each finished seed on the same episodes, then the
    spread of their mean returns (the IQM as ``ascent report`` computes it)."""
    import numpy as np

    from ascent.evaluate import evaluate
    from ascent.report import iqm

    done = [d for d in seeded if (d / "model.safetensors").exists()]
    if not done:
        raise AscentError(f"{args.run_dir} is a multi-seed run none of whose seeds has finished; "
                          f"continue it with: ascent train --resume {args.run_dir}")
    reports = {d.name: evaluate(d, episodes=args.episodes, deterministic=args.deterministic, seed=args.seed)
               for d in done}
    means = np.array([r["mean_return"] for r in reports.values()])
    unfinished = [d.name for d in seeded if d not in done]
    summary = {"seeds": len(done), "mean_return": float(means.mean()), "iqm": iqm(means), "min": float(means.min()),
               "max": float(means.max()), "unfinished": unfinished}
    if args.json:
        print(json.dumps({**summary, "runs": reports}))
        return 0
    kind = "deterministic" if args.deterministic else "stochastic"
    for name, r in reports.items():
        print(f"{name}: mean return {r['mean_return']:.2f} ± {r['std_return']:.2f}")
    print(f"{next(iter(reports.values()))['env_id']}, {counted(len(done), 'seed')} x "
          f"{counted(args.episodes, kind + ' episode')}: mean of the seeds' means {summary['mean_return']:.2f}, "
          f"IQM {summary['iqm']:.2f}, from {summary['min']:.2f} to {summary['max']:.2f}")
    if unfinished:
        print(f"not evaluated, no model yet: {', '.join(unfinished)}")
    return 0


def _eval_text(args: argparse.Namespace) -> int:
    from ascent.text.evaluate import evaluate_text

    if args.video or args.frames:
        raise AscentError(f"{'--video' if args.video else '--frames'}: a text run renders no frames; its eval prints "
                          "sample completions (ascent eval RUN_DIR)")
    report = evaluate_text(args.run_dir, prompts=200 if args.episodes is None else args.episodes,
                           greedy=not args.stochastic, seed=args.seed)
    if args.json:
        print(json.dumps(report))
        return 0
    kind = "sampled" if args.stochastic else "greedy"
    print(f"text:{report['task']}: held-out exact match {report['accuracy']:.1%} ({kind}, {report['prompts']} prompts); "
          f"the policy it started from: {report['accuracy_before']:.1%}")
    for prompt, before, after in report["samples"]:
        print(f"  {prompt!r}: {before!r} before, {after!r} after")
    return 0


def _plot(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ascent.files import atomic_write
    from ascent.plots import plot_runs
    from ascent.text.train import is_text_run

    # a multi-seed run's directory stands for its seeds (its own curves.png is drawn from them)
    dirs: list[str] = []
    for r in args.run_dirs:
        seeds = [str(d) for d in rundir.seed_dirs(r) or [] if (d / "episodes.csv").exists()]
        dirs.extend(seeds or [r])
    text = [is_text_run(r) for r in dirs]
    if any(text) and not all(text):
        raise AscentError("plot text runs and control runs apart: their curves have different axes")
    if all(text):
        from ascent.plots import plot_text_runs

        fig = plot_text_runs(dirs)
    else:
        fig = plot_runs(dirs, x=args.x)
    first = Path(args.run_dirs[0])
    out = Path(args.output) if args.output else (
        first / "curves.png" if len(args.run_dirs) == 1 else first.parent / f"{first.resolve().name}-compare.png")
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    atomic_write(out, buffer.getvalue())
    print(out)
    return 0


def _diagnose(args: argparse.Namespace) -> int:
    import ascent
    from ascent.diagnostics import format_table, run_diagnosis

    text = len(args.target) == 1 and args.target[0].startswith("text:")
    form = "text:TASK" if text else "RUN_DIR" if len(args.target) == 1 else "ALGO ENV_ID"
    ignored = {"text:TASK": ("steps", "points", "episodes", "env_kwargs"),
               "RUN_DIR": ("seed", "steps", "points", "set", "env_kwargs"), "ALGO ENV_ID": ()}[form]
    given = [f"--{name.replace('_', '-')}" for name in ignored if getattr(args, name) not in (None, [])]
    if given:
        raise AscentError(f"{', '.join(given)}: not for the {form} form of diagnose, which would ignore it")
    args.seed = 0 if args.seed is None else args.seed
    args.steps = 20_000 if args.steps is None else args.steps
    args.points = 4 if args.points is None else args.points
    args.episodes = 8 if args.episodes is None else args.episodes
    if args.batches < 2 or args.episodes < 1 or args.points < 1:
        raise AscentError("--batches must be >= 2, --episodes and --points >= 1")
    if text:
        from ascent.text.diagnose import diagnose_task, format_rows
        from ascent.text.tasks import TASKS

        name = args.target[0].split(":", 1)[1]
        if name not in TASKS:
            raise AscentError(f"unknown text task {name!r}; use one of {', '.join(TASKS)}")
        out = Path(args.out or f"runs/diagnose-text-{name}-s{args.seed}")
        sets: dict[str, Any] = _parse_sets(args.set)
        unknown = sorted(set(sets) - {"warmup_steps", "model_path"})
        if unknown:
            raise AscentError(f"diagnose text:{name} takes --set warmup_steps=N and --set model_path=DIR, "
                              f"not {', '.join(unknown)}")
        if "warmup_steps" in sets:
            if not sets["warmup_steps"].isdigit():
                raise AscentError(f"--set warmup_steps={sets['warmup_steps']}: give a whole number of steps")
            sets["warmup_steps"] = int(sets["warmup_steps"])
        print(format_rows(diagnose_task(TASKS[name](), out, batches=args.batches, seed=args.seed, **sets)))
    elif len(args.target) == 1:
        run_dir = Path(args.target[0])
        from ascent.text.train import is_text_run

        if is_text_run(run_dir):
            raise AscentError(f"{run_dir} is a text run; ascent diagnose text:TASK measures the text estimators' "
                              "gradients at a warmed-up policy")
        stats = run_diagnosis(run_dir, step=-1, batches=args.batches, episodes=args.episodes, out_dir=args.out)
        print(format_table(stats))
        out = Path(args.out or run_dir)
    elif len(args.target) == 2:
        algo, env_id = args.target
        out = Path(args.out or f"runs/diagnose-{algo}-{env_id.split(':')[-1].replace('/', '-')}-s{args.seed}")
        run = out / "run"
        for k in range(1, args.points + 1):
            stop = args.steps * k // args.points
            if k == 1:
                result = ascent.train(algo, env_id, seed=args.seed, steps=args.steps, target=float("inf"), out=run,
                                      overrides=_parse_sets(args.set), env_kwargs=_env_kwargs(args) or None,
                                      progress=False, stop_at_steps=stop)
            else:
                result = ascent.train(algo, resume=run, progress=False, stop_at_steps=stop)
            stats = run_diagnosis(run, step=result.steps, batches=args.batches, episodes=args.episodes, out_dir=out)
            print(f"after {result.steps:,} steps (100-episode average {result.avg100 or float('nan'):.1f}):")
            print(format_table(stats))
    else:
        raise AscentError("diagnose takes RUN_DIR, or ALGO ENV_ID")
    print(f"diagnostics: {out / 'diagnostics.csv'} and {out / 'diagnostics.png'}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        if args.command == "train":
            return _train(args)
        if args.command == "eval":
            return _eval(args)
        if args.command == "plot":
            return _plot(args)
        if args.command == "export":
            from ascent.export import export

            print(export(args.run_dir, args.output, args.format, args.distribution))
            return 0
        if args.command in ("sweep", "tune") and args.env_id.startswith("text:"):
            raise AscentError(f"ascent {args.command} trains control algorithms; for text estimators train a run per "
                              "setting and seed (ascent train ESTIMATOR text:TASK --seed K --set ...) and compare "
                              "them with ascent report")
        if args.command == "sweep":
            from ascent.sweep import parse_grid, sweep

            print(sweep(args.algo, args.env_id, parse_grid(args.grid), args.seeds, args.out, steps=args.steps,
                        backend=args.backend, ray_address=args.ray_address, overrides=_fixed_fields(args)))
            print(f"sweep: {Path(args.out) / 'report.md'}, report.png")
            return 0
        if args.command == "tune":
            from ascent.tune import tune

            result = tune(args.algo, args.env_id, args.trials, args.out, space=args.space, seeds=args.seeds,
                          steps=args.steps, backend=args.backend, ray_address=args.ray_address,
                          overrides=_fixed_fields(args))
            print(f"best of {len(result['trials'])} trials: {result['best_score']:.2f} (defaults "
                  f"{result['default_score']:.2f}): {result['best']}")
            print(f"preset: {Path(args.out) / 'best.toml'}; report: {Path(args.out) / 'report.md'}, trials.png")
            return 0
        if args.command == "report":
            from ascent.report import report

            out = args.output or (args.run_dirs[0] if len(args.run_dirs) == 1 else "report")
            print(report(args.run_dirs, out=out, group_by=args.group_by, metric=args.metric))
            print(f"report: {Path(out) / 'report.md'}, report.png")
            return 0
        if args.command == "diagnose":
            return _diagnose(args)
        if args.command == "config":
            from ascent.config import CONFIGS, describe

            text_task = args.env_id is not None and args.env_id.startswith("text:")
            if args.algo in CONFIGS and not args.text and not text_task:
                if args.env_id is not None:
                    from ascent.config import describe_for_env

                    print(describe_for_env(args.algo, args.env_id), end="")
                    return 0
                print(describe(args.algo))
                if args.algo == "reinforce":
                    print("(its text:TASK estimator's fields: ascent config reinforce --text)")
                return 0
            from ascent.text.train import ESTIMATORS, describe_text

            if text_task and args.algo not in ESTIMATORS:
                raise AscentError(f"{args.env_id} is a text task, which {args.algo} does not train; "
                                  f"use one of {', '.join(ESTIMATORS)}, e.g. ascent config grpo {args.env_id}")
            if args.algo not in ESTIMATORS:
                from ascent.errors import suggest

                names = list(ESTIMATORS if args.text else dict.fromkeys([*CONFIGS, *ESTIMATORS]))
                raise AscentError(f"unknown {'text estimator' if args.text else 'algorithm'} {args.algo!r}"
                                  f"{suggest(args.algo, names)}; choose one of {', '.join(names)}")
            print(describe_text(args.algo))
            return 0
    except AscentError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader of the output left (ascent config ppo | head): not a disk problem
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # the exit's flush has nowhere to fail
        return 141  # as a command ended by SIGPIPE
    except OSError as e:  # a full, read-only or missing disk path met outside ascent's own writes
        where = f" ({e.filename})" if e.filename else ""
        print(f"error: {e.strerror or e}{where}; check the path, its permissions and the free space", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


def run() -> None:
    """The ``ascent`` command: ``main()``, then an exit that skips the interpreter's teardown.

    Unwinding torch's module graph at exit costs ~0.3 s here, a fifth of a short run's fixed cost.
    By the time ``main`` returns every file the command wrote is closed, so the process runs its
    atexit handlers, flushes its streams and ends. A live non-daemon thread (a user's callback may
    start one) gets the ordinary exit, which waits for it.
    """
    code = main()
    if any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        sys.exit(code)
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == "__main__":
    run()
