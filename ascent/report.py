"""Statistics over many runs, done right: IQM and median with stratified-bootstrap confidence
intervals, the probability of improvement between groups, aggregate learning curves with
confidence bands, and performance profiles (after Agarwal et al., 2021, "Deep RL at the edge of
the statistical precipice"). Reads run directories only.
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomllib

from ascent.errors import AscentError
from ascent.logging import read_csv

__all__ = ["iqm", "stratified_bootstrap_ci", "probability_of_improvement", "find_runs", "report", "Run"]


def iqm(x: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50% (25% trimmed from each end)."""
    a = np.sort(np.asarray(x, dtype=np.float64).ravel())
    k = int(np.floor(0.25 * a.size))
    return float(a[k : a.size - k].mean()) if a.size - 2 * k > 0 else float(a.mean())


def stratified_bootstrap_ci(
    strata: Sequence[np.ndarray], statistic: Callable[[np.ndarray], float], reps: int = 2000,
    alpha: float = 0.05, seed: int = 0,
) -> tuple[float, float, float]:
    """(point, low, high): runs are resampled with replacement within each stratum (task)."""
    rng = np.random.default_rng(seed)
    point = statistic(np.concatenate(strata))
    stats = np.empty(reps)
    for r in range(reps):
        stats[r] = statistic(np.concatenate([s[rng.integers(0, len(s), len(s))] for s in strata]))
    lo, hi = np.quantile(stats, [alpha / 2, 1 - alpha / 2])
    return point, float(lo), float(hi)


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) + 0.5 P(X = Y) for a random run of each group (the Mann-Whitney U / (n m))."""
    x, y = np.asarray(x, dtype=np.float64)[:, None], np.asarray(y, dtype=np.float64)[None, :]
    return float(((x > y) + 0.5 * (x == y)).mean())


@dataclass
class Run:
    path: Path
    algo: str
    env_id: str
    steps: np.ndarray  # env step at the end of each episode (a text run: samples drawn at each evaluation)
    returns: np.ndarray  # each episode's return (a text run: each evaluation's held-out exact match)
    window: int = 100  # the trailing values "final" and the curves average (evaluations: 1, the last one)

    @property
    def final(self) -> float:
        """Mean return of the last 100 episodes (evaluations: the last one's mean return; a text
        run: its last held-out accuracy)."""
        return float(self.returns[-self.window:].mean())

    @property
    def text(self) -> bool:
        return self.env_id.startswith("text:")


METRICS = ("train", "eval")


def find_runs(paths: Sequence[str | Path], metric: str = "train") -> list[Run]:
    """Every run directory (one holding episodes.csv and config.toml) under ``paths``. ``metric``
    "train": each run's training episodes; "eval": its evaluations (``eval_every``), each a
    point, the last its final value (a text run is judged on its held-out evaluations either way)."""
    if metric not in METRICS:
        raise AscentError(f"metric {metric!r}: use 'train' (training episodes) or 'eval' (evaluations.csv)")
    runs = []
    for p in map(Path, paths):
        if not p.exists():
            raise AscentError(f"{p} does not exist")
        dirs = [p] if (p / "episodes.csv").exists() else sorted(d.parent for d in p.rglob("episodes.csv"))
        for d in dirs:
            cfg = tomllib.loads((d / "config.toml").read_text()) if (d / "config.toml").exists() else {}
            if "estimator" in cfg:  # a text run: its episodes.csv holds sampled completions, not returns
                text = _text_run(d, cfg)
                if text is not None:
                    runs.append(text)
                continue
            algo, env_id = cfg.get("algo", "?"), cfg.get("env_id", "?")
            if metric == "eval":
                evaluated = read_csv(d / "evaluations.csv") if (d / "evaluations.csv").exists() else {}
                if not evaluated.get("mean_return"):
                    raise AscentError(f"{d} has no evaluations; train with --set eval_every=N to make them, or "
                                      "report its training episodes (--metric train)")
                runs.append(Run(d, algo, env_id, np.asarray(evaluated["step"]), np.asarray(evaluated["mean_return"]),
                                window=1))
                continue
            eps = read_csv(d / "episodes.csv")
            if not eps.get("return"):
                continue
            runs.append(Run(d, algo, env_id, np.asarray(eps["step"]), np.asarray(eps["return"])))
    if not runs:
        raise AscentError(f"no run directories with episodes under {', '.join(map(str, paths))}")
    return runs


def _text_run(d: Path, cfg: dict) -> Run | None:
    """A text run's held-out accuracy at each evaluation, against the samples drawn by then."""
    updates = read_csv(d / "updates.csv") if (d / "updates.csv").exists() else {}
    accuracy = np.asarray(updates.get("eval/accuracy", []))
    if not accuracy.size:
        return None
    evaluated = ~np.isnan(accuracy)
    samples = np.asarray(updates["samples"])[evaluated]  # (a running count)
    task = cfg.get("task_name") or cfg.get("task", "?")  # the task's own name, a user's task's too
    return Run(d, str(cfg["estimator"]), f"text:{task}", samples, accuracy[evaluated], window=1)


def _group_key(run: Run, roots: Sequence[Path], by: str) -> str:
    if by == "algo":
        return run.algo
    if by == "env":
        return f"{run.algo} on {run.env_id}"
    for root in roots:
        if run.path == root or root in run.path.parents:
            return root.name
    return run.path.parent.name


def report(paths: Sequence[str | Path], out: str | Path | None = None, group_by: str = "path",
           reps: int = 2000, metric: str = "train") -> str:
    """Print-ready Markdown summary; writes report.md, report.csv and report.png to ``out``.
    ``metric``: judge each run on its last 100 training episodes ("train") or on its last
    evaluation, with curves over its evaluations ("eval"; see ``find_runs``)."""
    runs = find_runs(paths, metric)
    envs_seen = sorted({r.env_id for r in runs})
    if len(envs_seen) > 1 and group_by != "env":
        raise AscentError(f"these runs are of different envs ({', '.join(envs_seen)}), whose returns do not compare; "
                          "report each env apart, or pass --group-by env to summarise them side by side")
    roots = [Path(p) for p in paths]
    groups: dict[str, list[Run]] = {}
    for r in runs:
        groups.setdefault(_group_key(r, roots, group_by), []).append(r)
    accuracies = all(r.text for r in runs)
    measure = "held-out accuracy" if accuracies else "evaluation return" if metric == "eval" else "return"
    lines = [f"| group | env | runs | IQM final {measure} [95% CI] "
             "| median [95% CI] | mean |", "|---|---|---|---|---|---|"]
    fmt = ".3f" if accuracies else ".1f"
    rows = []
    for g, rs in groups.items():
        by_env: dict[str, list[float]] = {}
        for r in rs:
            by_env.setdefault(r.env_id, []).append(r.final)
        strata = [np.asarray(v) for v in by_env.values()]
        i = stratified_bootstrap_ci(strata, iqm, reps)
        m = stratified_bootstrap_ci(strata, lambda a: float(np.median(a)), reps)
        mean = float(np.concatenate(strata).mean())
        envs = ", ".join(by_env)
        if len(rs) < 2:  # one run has no spread to bootstrap: say so rather than print [x, x]
            lines.append(f"| {g} | {envs} | 1 | {i[0]:{fmt}} [no interval: 1 run] | {m[0]:{fmt}} [no interval: 1 run] "
                         f"| {mean:{fmt}} |")
            i, m = (i[0], float("nan"), float("nan")), (m[0], float("nan"), float("nan"))
        else:
            lines.append(f"| {g} | {envs} | {len(rs)} | {i[0]:{fmt}} [{i[1]:{fmt}}, {i[2]:{fmt}}] "
                         f"| {m[0]:{fmt}} [{m[1]:{fmt}}, {m[2]:{fmt}}] | {mean:{fmt}} |")
        rows.append({"group": g, "env": envs, "runs": len(rs), "iqm": i[0], "iqm_low": i[1], "iqm_high": i[2],
                     "median": m[0], "median_low": m[1], "median_high": m[2], "mean": mean})
    names = list(groups)
    if len(names) >= 2:
        lines += ["", "| P(row > column) | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
        finals = {g: np.asarray([r.final for r in rs]) for g, rs in groups.items()}
        for a in names:
            cells = []
            for b in names:
                if a == b:
                    cells.append("—")
                    continue
                p = probability_of_improvement(finals[a], finals[b])
                rng = np.random.default_rng(0)
                boots = [probability_of_improvement(finals[a][rng.integers(0, len(finals[a]), len(finals[a]))],
                                                    finals[b][rng.integers(0, len(finals[b]), len(finals[b]))])
                         for _ in range(min(reps, 1000))]
                lo, hi = np.quantile(boots, [0.025, 0.975])
                cells.append(f"{p:.2f} [{lo:.2f}, {hi:.2f}]")
            lines.append(f"| {a} | " + " | ".join(cells) + " |")
    text = "\n".join(lines)
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.md").write_text(text + "\n")
        with open(out / "report.csv", "w", newline="") as f:
            w = csv.DictWriter(f, list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        _plot(groups, out / "report.png", reps)
    return text


def _plot(groups: dict[str, list[Run]], path: Path, reps: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ascent.plots import moving_average

    fig, (ax_c, ax_p) = plt.subplots(1, 2, figsize=(12, 4))
    rng = np.random.default_rng(0)
    all_finals = np.concatenate([[r.final for r in rs] for rs in groups.values()])
    taus = np.linspace(all_finals.min(), all_finals.max(), 60) if all_finals.size else np.zeros(1)
    for g, rs in groups.items():
        end = min(r.steps[-1] for r in rs)
        grid = np.linspace(0, end, 60)
        curves = np.stack([np.interp(grid, r.steps, moving_average(r.returns, r.window)) for r in rs])  # [runs, 60]
        point = np.array([iqm(c) for c in curves.T])
        boots = np.stack([[iqm(c) for c in curves[rng.integers(0, len(rs), len(rs))].T] for _ in range(min(reps, 300))])
        lo, hi = np.quantile(boots, [0.025, 0.975], axis=0)
        ax_c.plot(grid, point, label=f"{g} (IQM of {len(rs)})")
        ax_c.fill_between(grid, lo, hi, alpha=0.25)
        finals = np.asarray([r.final for r in rs])
        prof = np.array([(finals > t).mean() for t in taus])
        pb = np.stack([[(finals[rng.integers(0, len(finals), len(finals))] > t).mean() for t in taus]
                       for _ in range(300)])
        plo, phi = np.quantile(pb, [0.025, 0.975], axis=0)
        ax_p.plot(taus, prof, label=g)
        ax_p.fill_between(taus, plo, phi, alpha=0.25)
    text = all(r.text for rs in groups.values() for r in rs)
    metric = "held-out accuracy" if text else "return"
    ax_c.set(title=f"{'held-out exact match' if text else '100-episode average return'} (IQM, 95% bootstrap CI)",
             xlabel="samples" if text else "env steps", ylabel=metric)
    ax_p.set(title="performance profile", xlabel=f"final {metric} τ", ylabel="fraction of runs > τ")
    for ax in (ax_c, ax_p):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
