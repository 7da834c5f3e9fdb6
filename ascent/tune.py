"""``ascent tune``: hyperparameter search on Optuna for your own env.

Each trial samples a config from the search space (TPE), trains it over K seeds and scores it by
the mean deterministic evaluation of the trained agents (10 episodes each). While a trial trains,
its 100-episode training average is reported at 20 points of the budget, and Optuna's median
pruner stops a trial whose curve falls below the median of the earlier trials at the same point.
Trial 0 is always the defaults (the preset, if any), scored the same way, so the best config found
is never worse than what you started from on this objective; the sampler's first trial starts
from them too, where they lie inside the search space.

The search space is a TOML file of one table per config field::

    [lr]
    low = 1e-4
    high = 3e-3
    log = true
    [num_steps]
    choices = [256, 512, 1024, 2048]
    [epochs]
    low = 3
    high = 20        # two integers: an integer range

``SPACES`` holds the default per algorithm. The tune directory gets ``best.toml`` (a preset file:
``ascent train ALGO ENV --preset best.toml``), ``trials.csv``, ``report.md`` and ``trials.png``,
and one run directory per trial and seed under ``trials/``.
"""

from __future__ import annotations

import csv
import math
import statistics
import sys
from pathlib import Path
from typing import Any

from ascent.config import load_preset, make_config, to_toml
from ascent.errors import AscentError

__all__ = ["SPACES", "tune", "load_space"]

SPACES: dict[str, dict[str, dict[str, Any]]] = {
    "ppo": {
        "lr": {"low": 1e-4, "high": 5e-3, "log": True},
        "num_steps": {"choices": [128, 256, 512, 1024, 2048]},
        "minibatch_size": {"choices": [64, 128, 256]},
        "epochs": {"low": 3, "high": 20},
        "gamma": {"choices": [0.95, 0.98, 0.99, 0.995, 0.999]},
        "gae_lambda": {"choices": [0.8, 0.9, 0.95, 0.98]},
        "clip_range": {"choices": [0.1, 0.2, 0.3]},
        "ent_coef": {"low": 1e-8, "high": 1e-2, "log": True},
    },
    "a2c": {
        "lr": {"low": 1e-4, "high": 3e-3, "log": True},
        "num_steps": {"choices": [5, 8, 16, 32]},
        "gamma": {"choices": [0.95, 0.98, 0.99, 0.995]},
        "gae_lambda": {"choices": [0.9, 0.95, 1.0]},
        "ent_coef": {"low": 1e-8, "high": 1e-2, "log": True},
    },
    "trpo": {
        "max_kl": {"low": 1e-3, "high": 5e-2, "log": True},
        "num_steps": {"choices": [256, 512, 1024, 2048]},
        "gamma": {"choices": [0.95, 0.98, 0.99, 0.995]},
        "gae_lambda": {"choices": [0.9, 0.95, 0.98]},
        "lr": {"low": 1e-4, "high": 3e-3, "log": True},
    },
    "reinforce": {
        "lr": {"low": 1e-4, "high": 1e-2, "log": True},
        "gamma": {"choices": [0.95, 0.98, 0.99, 0.995]},
        "episodes_per_update": {"choices": [1, 2, 4, 8, 16]},
    },
}
REPORT_POINTS = 20


def _import_optuna() -> Any:
    try:
        import optuna
    except ImportError:
        raise AscentError("ascent tune needs Optuna: pip install 'ascent[tune]'") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def load_space(path: str | Path | None, algo: str) -> dict[str, dict[str, Any]]:
    """The search space: a TOML file's, or the default for ``algo``; each entry checked."""
    if path is None:
        if algo not in SPACES:
            raise AscentError(f"no default search space for {algo!r}; give one with --space FILE")
        return SPACES[algo]
    space = load_preset(path)
    for key, spec in space.items():
        ok = isinstance(spec, dict) and (
            ("choices" in spec and isinstance(spec["choices"], list) and spec["choices"])
            or ({"low", "high"} <= set(spec) and spec["low"] < spec["high"]))
        if not ok:
            raise AscentError(f"search space {path}: [{key}] needs choices = [...] or low and high (low < high)")
    return space


def _suggest(trial: Any, space: dict[str, dict[str, Any]]) -> dict[str, Any]:
    values = {}
    for key, spec in space.items():
        if "choices" in spec:
            values[key] = trial.suggest_categorical(key, spec["choices"])
        elif isinstance(spec["low"], int) and isinstance(spec["high"], int) and not spec.get("log"):
            values[key] = trial.suggest_int(key, spec["low"], spec["high"])
        else:
            values[key] = trial.suggest_float(key, float(spec["low"]), float(spec["high"]), log=bool(spec.get("log")))
    return values


def _score(algo: str, env_id: str, values: dict[str, Any], seeds: int, steps: int | None, out: Path,
           report: Any = None) -> float:
    """Train ``values`` over ``seeds`` seeds; the mean deterministic evaluation, or -inf when pruned."""
    import ascent

    scores = []
    for seed in range(seeds):
        run = ascent.train(algo, env_id, seed=seed, steps=steps, target=None, out=out / f"seed_{seed}",
                           overrides=values, progress=False, on_update=_Reporter(report, steps, seed))
        if run.stop_reason == "stopped by on_update":
            return -math.inf
        scores.append(ascent.evaluate(run.run_dir, episodes=10, deterministic=True)["mean_return"])
    return statistics.mean(scores)


class _Reporter:
    """``on_update`` that reports a trial's running mean return at REPORT_POINTS points of its
    budget (each seed's points numbered after the previous seed's) and stops it when pruned."""

    def __init__(self, report: Any, steps: int | None, seed: int) -> None:
        self.report, self.steps, self.seed, self.last = report, steps, seed, 0

    def __call__(self, event: Any) -> bool:
        if self.report is None or not self.steps:
            return True
        point = event.steps * REPORT_POINTS // self.steps
        if point <= self.last or event.mean_return is None or not math.isfinite(event.mean_return):
            return True
        self.last = point
        return bool(self.report(self.seed * REPORT_POINTS + point, event.mean_return))


def _ray_trial(algo: str, env_id: str, values: dict[str, Any], seeds: int, steps: int | None, out: str) -> float:
    import torch

    from ascent.train import share_cores

    torch.set_num_threads(1)
    share_cores(1)  # a trial among others: its update keeps to one core
    return _score(algo, env_id, values, seeds, steps, Path(out))


def tune(algo: str, env_id: str, trials: int, out: str | Path, *, space: str | Path | None = None, seeds: int = 1,
         steps: int | None = None, backend: str = "local", ray_address: str = "", seed: int = 0,
         overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run the search; returns {"best": values, "best_score": s, "default_score": s, "trials": [...]}.
    ``overrides`` are config fields fixed in every trial (``--set``), the defaults' trial included,
    and written into best.toml with the best values."""
    optuna = _import_optuna()
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise AscentError(f"tune directory {out} is not empty; choose another --out")
    if trials < 1 or seeds < 1:
        raise AscentError("--trials and --seeds must be at least 1")
    grid = load_space(space, algo)
    fixed = dict(overrides or {})
    base = make_config(algo, env_id, fixed)  # the defaults with the preset and the fixed fields: trial 0
    for key in grid:
        if not hasattr(base, key):
            raise AscentError(f"search space names {key!r}, which is not a {algo} config field")
        if key in fixed:
            raise AscentError(f"{key} is both fixed (--set) and searched (the space); drop one")
    steps = steps or base.total_steps
    study = optuna.create_study(direction="maximize", sampler=optuna.samplers.TPESampler(seed=seed),
                                pruner=optuna.pruners.MedianPruner(n_startup_trials=2, n_warmup_steps=2))
    defaults = {k: getattr(base, k) for k in grid}
    # the first sampled trial starts from the defaults where they lie in the space (a default
    # outside it, like ent_coef = 0 on a log scale, is left to the sampler)
    study.enqueue_trial({k: v for k, v in defaults.items() if _in_space(v, grid[k])})
    out.mkdir(parents=True)
    rows: list[dict[str, Any]] = []

    def record(number: int, values: dict[str, Any], score: float, state: str) -> None:
        rows.append({"trial": number, "score": score, "state": state, **values})
        print(f"trial {number}: {state}, score {score:.2f}", file=sys.stderr)

    # trial 0 is the defaults themselves, scored the same way, outside the sampler's space
    record(0, defaults, _score(algo, env_id, fixed, seeds, steps, out / "trials" / "trial_0"), "complete")
    trials -= 1

    if backend == "ray":
        from ascent.distributed.ray_collector import init_ray

        ray = init_ray(ray_address)
        task = ray.remote(num_cpus=1)(_ray_trial)
        width = max(1, int(ray.cluster_resources().get("CPU", 1)))
        done = 0
        while done < trials:  # batches of asked trials, no pruning across processes
            batch = [study.ask() for _ in range(min(width, trials - done))]
            sampled = [_checked(algo, env_id, _suggest(t, grid), fixed) for t in batch]
            scores = ray.get([task.remote(algo, env_id, {**fixed, **v}, seeds, steps,
                                          str(out / "trials" / f"trial_{t.number + 1}")) for t, v in zip(batch, sampled)])
            for t, v, s in zip(batch, sampled, scores):
                study.tell(t, s)
                record(t.number + 1, v, s, "complete")
            done += len(batch)
    else:
        for _ in range(trials):
            trial = study.ask()
            values = _checked(algo, env_id, _suggest(trial, grid), fixed)

            def report(step: int, value: float, trial: Any = trial) -> bool:
                trial.report(value, step)
                return not trial.should_prune()

            number = trial.number + 1
            score = _score(algo, env_id, {**fixed, **values}, seeds, steps, out / "trials" / f"trial_{number}", report)
            if score == -math.inf:
                study.tell(trial, state=optuna.trial.TrialState.PRUNED)
                record(number, values, score, "pruned")
            else:
                study.tell(trial, score)
                record(number, values, score, "complete")
    complete = [r for r in rows if r["state"] == "complete"]
    if not complete:
        raise AscentError("every trial was pruned; give more --steps or fewer --trials")
    best = max(complete, key=lambda r: r["score"])
    best_values = {k: best[k] for k in grid}
    default_score = next(r["score"] for r in rows if r["trial"] == 0)
    _write(out, algo, env_id, {**fixed, **best_values}, best["score"], default_score, rows, list(grid), steps, seeds)
    return {"best": best_values, "best_score": best["score"], "default_score": default_score, "trials": rows}


def _in_space(value: Any, spec: dict[str, Any]) -> bool:
    if "choices" in spec:
        return value in spec["choices"]
    return spec["low"] <= value <= spec["high"] and (value > 0 or not spec.get("log"))


def _checked(algo: str, env_id: str, values: dict[str, Any], fixed: dict[str, Any]) -> dict[str, Any]:
    """A sampled config that does not validate (a minibatch that does not divide the batch) is
    mended to the nearest valid one rather than wasted."""
    try:
        make_config(algo, env_id, {**fixed, **values})
    except AscentError:
        if "minibatch_size" in values and "num_steps" in values:
            values = {**values, "minibatch_size": math.gcd(int(values["minibatch_size"]),
                                                             int(values["num_steps"]))}
        make_config(algo, env_id, {**fixed, **values})
    return values


def _write(out: Path, algo: str, env_id: str, best: dict[str, Any], best_score: float, default_score: float,
           rows: list[dict[str, Any]], keys: list[str], steps: int, seeds: int) -> None:
    cfg = make_config(algo, env_id, {**best, "total_steps": steps})
    text = to_toml(cfg, note=f"best of {len(rows)} trials of ascent tune {algo} {env_id} ({seeds} seed(s), "
                             f"{steps:,} steps): mean deterministic return {best_score:.2f}, defaults "
                             f"{default_score:.2f}")
    # a preset holds fields, not the env or the algorithm
    (out / "best.toml").write_text("\n".join(line for line in text.splitlines()
                                             if not line.startswith(("algo =", "env_id =", "seed ="))) + "\n")
    with open(out / "trials.csv", "w", newline="") as f:
        w = csv.DictWriter(f, ["trial", "state", "score", *keys])
        w.writeheader()
        w.writerows(rows)
    lines = [f"# ascent tune {algo} {env_id}", "",
             f"{len(rows)} trials, {seeds} seed(s) each, {steps:,} env steps; score: mean deterministic return "
             "over 10 episodes per seed.", "",
             f"Best: {best_score:.2f} (defaults: {default_score:.2f}); `ascent train {algo} {env_id} --preset "
             f"{out / 'best.toml'}` trains it.", "",
             "| trial | state | score | " + " | ".join(keys) + " |", "|---" * (3 + len(keys)) + "|"]
    for r in rows:
        lines.append(f"| {r['trial']} | {r['state']} | {r['score']:.2f} | " + " | ".join(f"{r[k]:.4g}"
                     if isinstance(r[k], float) else str(r[k]) for k in keys) + " |")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    done = [r for r in rows if r["state"] == "complete"]
    ax.scatter([r["trial"] for r in done], [r["score"] for r in done], s=14, label="trial")
    best_so_far, running = [], -math.inf
    for r in rows:
        running = max(running, r["score"]) if r["state"] == "complete" else running
        best_so_far.append(running)
    ax.step([r["trial"] for r in rows], best_so_far, where="post", color="C1", label="best so far")
    ax.set(xlabel="trial", ylabel="mean deterministic return", title=f"ascent tune {algo} {env_id}")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "trials.png", dpi=110)
    plt.close(fig)
