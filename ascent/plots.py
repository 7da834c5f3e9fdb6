"""Figures drawn from run files only (episodes.csv, updates.csv), never from live trainer objects."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ascent.errors import AscentError
from ascent.logging import read_csv

__all__ = ["plot_runs", "save_curves", "moving_average"]


def moving_average(x: Sequence[float] | np.ndarray, window: int = 100) -> np.ndarray:
    """Mean of the last ``window`` values at each point (fewer at the start)."""
    a = np.asarray(x, dtype=np.float64)
    if a.size == 0:
        return a
    c = np.cumsum(np.insert(a, 0, 0.0))
    idx = np.arange(1, a.size + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def _loss_key(cols: dict[str, list[float]]) -> str | None:
    for k in ("loss/total", "loss/policy"):
        if k in cols:
            return k
    return None


def plot_runs(run_dirs: Sequence[str | Path], labels: Sequence[str] | None = None) -> Any:
    """Reward per episode with its 100-episode average, and the loss per update, for each run."""
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg",) and not _interactive():
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_r, ax_a, ax_l) = plt.subplots(1, 3, figsize=(15, 4))
    ax_v = None
    for i, run in enumerate(run_dirs):
        run = Path(run)
        if not (run / "episodes.csv").exists():
            raise AscentError(f"{run} has no episodes.csv; is it an ascent run directory?")
        label = labels[i] if labels else run.name
        eps = read_csv(run / "episodes.csv")
        returns = eps.get("return", [])
        x = np.arange(1, len(returns) + 1)
        ax_r.plot(x, returns, lw=0.6, alpha=0.5 if len(run_dirs) > 1 else 0.8, label=label)
        ax_a.plot(x, moving_average(returns), lw=1.5, label=label)
        ups = read_csv(run / "updates.csv") if (run / "updates.csv").exists() else {}
        if "loss/policy" in ups:
            ax_l.plot(ups["update"], ups["loss/policy"], lw=0.8, label=f"{label} policy loss")
            if "loss/value" in ups:  # on its own axis: squared returns dwarf the policy loss
                ax_v = ax_v or ax_l.twinx()
                ax_v.plot(ups["update"], ups["loss/value"], lw=0.8, ls="--", color=f"C{i + 1}",
                          label=f"{label} value loss (right)")
        elif (key := _loss_key(ups)) is not None:
            ax_l.plot(ups["update"], ups[key], lw=0.8, label=f"{label} {key}")
    ax_r.set(title="Reward per episode", xlabel="episode", ylabel="return")
    ax_a.set(title="Average reward (last 100 episodes)", xlabel="episode", ylabel="100-episode average")
    ax_l.set(title="Loss per update", xlabel="update", ylabel="policy loss")
    if ax_v is not None:
        ax_v.set_ylabel("value loss")
        ax_v.legend(fontsize=7, loc="lower right")
    for ax in (ax_r, ax_a, ax_l):
        ax.grid(alpha=0.3)
        if ax.has_data():
            ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _interactive() -> bool:
    try:
        from IPython import get_ipython  # type: ignore[import-not-found]

        return get_ipython() is not None
    except ImportError:
        return False


def save_curves(run_dir: str | Path, out: str | Path | None = None) -> Path:
    import matplotlib.pyplot as plt

    fig = plot_runs([run_dir])
    path = Path(out) if out else Path(run_dir) / "curves.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
