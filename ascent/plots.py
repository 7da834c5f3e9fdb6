"""Figures drawn from run files only (episodes.csv, updates.csv), never from live trainer objects."""

from __future__ import annotations

import io
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ascent.errors import AscentError
from ascent.files import atomic_write
from ascent.logging import read_csv

__all__ = ["plot_runs", "save_curves", "moving_average", "CurvesDrawer"]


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
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    atomic_write(path, buffer.getvalue())  # a kill mid-draw leaves the old figure or none, never half of one
    return path


class CurvesDrawer:
    """Draws a run's curves.png in a helper process started with the run.

    Importing matplotlib and laying out a first figure take longer than a short training run
    (~0.7 s here); the helper does that on the other core while the run trains, then waits for the
    run directory. ``draw`` hands it over and waits for the file, so the figure still exists when
    ``train`` returns. Where the helper cannot start or fails, ``draw`` draws in this process.
    """

    def __init__(self) -> None:
        # The helper loads this module without running ascent/__init__.py (which imports torch, ~1 s):
        # an empty package object stands in for ``ascent``, and its submodules load from this folder.
        code = ("import sys, types; pkg = types.ModuleType('ascent'); pkg.__path__ = [sys.argv[1]]; "
                "sys.modules['ascent'] = pkg; from ascent.plots import _serve; _serve()")
        try:
            self._proc: subprocess.Popen[bytes] | None = subprocess.Popen(
                [sys.executable, "-c", code, str(Path(__file__).resolve().parent)], stdin=subprocess.PIPE,
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env={**os.environ, "MPLBACKEND": "Agg"})
        except OSError:
            self._proc = None

    def draw(self, run_dir: Path) -> Path:
        proc, self._proc = self._proc, None
        out = Path(run_dir) / "curves.png"
        if proc is not None:
            try:
                _, err = proc.communicate(f"{Path(run_dir).resolve()}\n".encode(), timeout=120)
                if proc.returncode == 0 and out.exists():
                    return out
            except (OSError, subprocess.SubprocessError):
                proc.kill()
        return save_curves(run_dir)

    def close(self) -> None:
        """Stop the helper without drawing (the run failed)."""
        if self._proc is not None:
            self._proc.kill()
            self._proc.wait()
            self._proc = None


def _serve() -> None:
    """The helper's side of ``CurvesDrawer``: import and warm up, then draw the run it is given."""
    import matplotlib

    matplotlib.use("Agg")
    import io

    import matplotlib.pyplot as plt

    # a throwaway figure with lines, text and a legend loads the fonts and the PNG writer now,
    # while the run trains, rather than after it
    fig, ax = plt.subplots()
    ax.plot([0, 1], label="warm-up")
    ax.set(title="warm-up", xlabel="x", ylabel="y")
    ax.legend()
    fig.savefig(io.BytesIO(), format="png", dpi=110)
    plt.close(fig)
    line = sys.stdin.readline().strip()
    if line:
        save_curves(line)
