"""Figures drawn from run files only (episodes.csv, updates.csv), never from live trainer objects."""

from __future__ import annotations

import atexit
import io
import json
import math
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ascent.errors import AscentError
from ascent.files import atomic_write
from ascent.logging import read_csv

__all__ = ["plot_runs", "save_curves", "plot_text_runs", "save_text_curves", "moving_average", "CurvesDrawer"]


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


def _pyplot() -> Any:
    """pyplot, on the Agg backend unless a notebook or a display asked for another."""
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg",) and not _interactive():
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_runs(run_dirs: Sequence[str | Path], labels: Sequence[str] | None = None, x: str = "episodes") -> Any:
    """Reward per episode with its 100-episode average, and the losses per update, for each run:
    one colour per run in every panel, the run's target (or the env's threshold) as a dotted line,
    against episodes or env steps (``x="steps"``)."""
    plt = _pyplot()
    from matplotlib.lines import Line2D

    if x not in ("episodes", "steps"):
        raise AscentError(f"x={x!r}: plot against 'episodes' or 'steps'")
    fig, (ax_r, ax_a, ax_l) = plt.subplots(1, 3, figsize=(15, 4.2))
    ax_v = None
    evaluated = False
    targets: set[float] = set()
    for i, run in enumerate(run_dirs):
        run = Path(run)
        if not (run / "episodes.csv").exists():
            raise AscentError(f"{run} has no episodes.csv; is it an ascent run directory?")
        colour = f"C{i % 10}"
        label = labels[i] if labels else run.name
        eps = read_csv(run / "episodes.csv")
        returns = eps.get("return", [])
        xs = np.asarray(eps.get("step", [])) if x == "steps" else np.arange(1, len(returns) + 1)
        ax_r.plot(xs, returns, lw=0.6, alpha=0.5 if len(run_dirs) > 1 else 0.8, color=colour, label=label)
        ax_a.plot(xs, moving_average(returns), lw=1.5, color=colour, label=label)
        if (run / "evaluations.csv").exists():  # eval_every: the evaluations' means, over the training average
            evals = read_csv(run / "evaluations.csv")
            at = np.asarray(evals.get("step", []))
            if x == "episodes":  # the episodes finished by each evaluation's step
                at = np.searchsorted(np.asarray(eps.get("step", [])), at, side="right")
            ax_a.plot(at, evals.get("mean_return", []), marker="o", ms=3, lw=0.8, ls="--", color=colour)
            evaluated = True
        target = _target(run)
        if target is not None:
            targets.add(target)
        ups = read_csv(run / "updates.csv") if (run / "updates.csv").exists() else {}
        ux = ups.get("step" if x == "steps" else "update", [])
        if "loss/policy" in ups:
            ax_l.plot(ux, ups["loss/policy"], lw=0.8, color=colour)
            if "loss/value" in ups:  # on its own axis: squared returns dwarf the policy loss
                ax_v = ax_v or ax_l.twinx()
                ax_v.plot(ux, ups["loss/value"], lw=0.8, ls="--", color=colour)
        elif (key := _loss_key(ups)) is not None:
            ax_l.plot(ux, ups[key], lw=0.8, color=colour)
    for t in sorted(targets):
        for ax in (ax_r, ax_a):
            ax.axhline(t, color="0.4", lw=0.8, ls=":")
    xlabel = "env steps" if x == "steps" else "episode"
    ax_r.set(title="Reward per episode", xlabel=xlabel, ylabel="return")
    ax_a.set(title="Average reward (last 100 episodes)", xlabel=xlabel, ylabel="100-episode average")
    ax_l.set(title="Loss per update", xlabel="env steps" if x == "steps" else "update", ylabel="policy loss")
    for ax in (ax_r, ax_a, ax_l):
        ax.grid(alpha=0.3)
    if ax_r.has_data():  # the runs named once, in the average panel; the loss panel says which line is which
        handles = [Line2D([], [], color=f"C{i % 10}") for i in range(len(run_dirs))]
        names = [str(labels[i]) if labels else Path(r).name for i, r in enumerate(run_dirs)]
        if targets:
            handles.append(Line2D([], [], color="0.4", ls=":"))
            names.append("target")
        if evaluated:
            handles.append(Line2D([], [], color="0.2", marker="o", ms=3, lw=0.8, ls="--"))
            names.append("evaluation (eval_every)")
        ax_a.legend(handles, names, fontsize=7, loc="lower right")
    styles = [Line2D([], [], color="0.2", lw=0.8, label="policy loss (left)")]
    if ax_v is not None:
        ax_v.set_ylabel("value loss")
        styles.append(Line2D([], [], color="0.2", lw=0.8, ls="--", label="value loss (right)"))
    ax_l.legend(handles=styles, fontsize=7, loc="upper right")
    # fixed margins sized for this figure: tight_layout measures every tick label first, which
    # costs about as much as drawing the figure, at the end of every run
    fig.subplots_adjust(left=0.045, right=0.955, bottom=0.12, top=0.93, wspace=0.3)
    return fig


def plot_text_runs(run_dirs: Sequence[str | Path], labels: Sequence[str] | None = None) -> Any:
    """A text run's curves (``ascent.text``): the mean reward of each update's samples with its
    20-update average, the held-out exact match, and the policy loss with the KL to the
    reference, each against the completions sampled so far; one colour per run."""
    plt = _pyplot()
    from matplotlib.lines import Line2D

    fig, (ax_r, ax_a, ax_l) = plt.subplots(1, 3, figsize=(15, 4.2))
    ax_k = ax_l.twinx()
    for i, run in enumerate(run_dirs):
        ups = read_csv(Path(run) / "updates.csv") if (Path(run) / "updates.csv").exists() else {}
        if "samples" not in ups:
            raise AscentError(f"{run} has no text updates.csv; is it a text run directory?")
        colour, xs = f"C{i % 10}", ups["samples"]
        ax_r.plot(xs, ups["reward/mean"], lw=0.6, alpha=0.4, color=colour)
        ax_r.plot(xs, moving_average(ups["reward/mean"], 20), lw=1.5, color=colour)
        ax_a.plot(xs, ups["eval/accuracy"], lw=1.5, color=colour)
        if "loss/policy" in ups:
            ax_l.plot(xs, ups["loss/policy"], lw=0.8, color=colour)
        if "policy/kl_ref" in ups:
            ax_k.plot(xs, ups["policy/kl_ref"], lw=0.8, ls="--", color=colour)
    ax_r.set(title="Mean reward per update (20-update average)", xlabel="completions sampled", ylabel="reward")
    ax_a.set(title="Held-out exact match", xlabel="completions sampled", ylabel="accuracy", ylim=(-0.02, 1.02))
    ax_l.set(title="Loss per update", xlabel="completions sampled", ylabel="policy loss")
    ax_k.set_ylabel("KL to the reference")
    for ax in (ax_r, ax_a, ax_l):
        ax.grid(alpha=0.3)
    names = [str(labels[i]) if labels else Path(r).name for i, r in enumerate(run_dirs)]
    ax_a.legend([Line2D([], [], color=f"C{i % 10}") for i in range(len(run_dirs))], names, fontsize=7, loc="lower right")
    ax_l.legend([Line2D([], [], color="0.2", lw=0.8), Line2D([], [], color="0.2", lw=0.8, ls="--")],
                ["policy loss (left)", "KL to the reference (right)"], fontsize=7, loc="upper right")
    fig.subplots_adjust(left=0.045, right=0.955, bottom=0.12, top=0.93, wspace=0.3)
    return fig


def save_text_curves(run_dirs: Sequence[str | Path], out: str | Path) -> Path:
    """``plot_text_runs`` into the PNG ``out``, atomically."""
    return _write_png(plot_text_runs(run_dirs), Path(out))


def _target(run: Path) -> float | None:
    """The return the run stopped at (run.json's target: its own, or the env's threshold)."""
    try:
        value = json.loads((run / "run.json").read_text()).get("target")
    except (OSError, ValueError):
        return None
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def _interactive() -> bool:
    try:
        from IPython import get_ipython  # type: ignore[import-not-found]

        return get_ipython() is not None
    except ImportError:
        return False


def save_curves(run_dir: str | Path | Sequence[str | Path], out: str | Path | None = None,
                x: str = "episodes") -> Path:
    """One run's curves (or several runs' in one figure) into ``out``, RUN_DIR/curves.png by default."""
    runs = [run_dir] if isinstance(run_dir, (str, Path)) else list(run_dir)
    fig = plot_runs(runs, x=x)  # (it picks the backend before pyplot loads)
    return _write_png(fig, Path(out) if out else Path(runs[0]) / "curves.png")


def _write_png(fig: Any, path: Path) -> Path:
    """``fig`` as a PNG at ``path``, atomically, then closed."""
    import matplotlib.pyplot as plt

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    atomic_write(path, buffer.getvalue())  # a kill mid-draw leaves the old figure or none, never half of one
    return path


BACKGROUND = True
"""Whether ``CurvesDrawer`` draws in a helper process; a process that trains many runs one after
another (``ascent.multiseed``'s workers) imports matplotlib once and draws in place instead."""

_DRAW_TIMEOUT_S = 120.0


class _Helper:
    """The process that draws: it imports matplotlib and lays out a first figure once, then draws
    every request it is sent until its stdin closes. One per process, shared by the runs it trains
    one after another (a sweep's or a tuning's trials), so the import is paid once, not per run."""

    def __init__(self, nice: int) -> None:
        # The helper loads this module without running ascent/__init__.py (which imports torch, ~1 s):
        # an empty package object stands in for ``ascent``, and its submodules load from this folder.
        code = ("import sys, types; pkg = types.ModuleType('ascent'); pkg.__path__ = [sys.argv[1]]; "
                "sys.modules['ascent'] = pkg; from ascent.plots import _serve; _serve()")
        self.owner = os.getpid()
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code, str(Path(__file__).resolve().parent)], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env={**os.environ, "MPLBACKEND": "Agg"})
        self.nice = 0
        self.lower_priority(nice)
        self.requests = 0
        # one reader for the helper's life, so an answer is never taken by a reader of an earlier request
        self.answers: queue.Queue[bytes] = queue.Queue()
        threading.Thread(target=self._read, args=(self.proc.stdout,), daemon=True).start()

    def _read(self, stdout: Any) -> None:
        for line in iter(stdout.readline, b""):
            self.answers.put(line)
        self.answers.put(b"")

    def alive(self) -> bool:
        return self.owner == os.getpid() and self.proc.poll() is None  # (a forked child starts its own)

    def lower_priority(self, nice: int) -> None:
        """At least ``nice`` below this process (a priority, once lowered, is not raised again)."""
        if nice <= self.nice:
            return
        try:
            os.setpriority(os.PRIO_PROCESS, self.proc.pid, min(os.getpriority(os.PRIO_PROCESS, 0) + nice, 19))
            self.nice = nice
        except (OSError, AttributeError):  # not permitted, or no such call here: it runs at ours
            pass

    def draw(self, request: dict[str, Any]) -> bool:
        """Send one figure to draw and wait for the helper's answer; False where it failed or hung."""
        self.requests += 1
        ident = str(self.requests)
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write((json.dumps({**request, "id": ident}) + "\n").encode())
            self.proc.stdin.flush()
        except OSError:
            self.stop()
            return False
        deadline = time.monotonic() + _DRAW_TIMEOUT_S
        while True:  # answers to a request given up on (an interrupted run's) are skipped
            try:
                answer = self.answers.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                self.stop()
                return False
            if not answer:  # it exited
                return False
            words = answer.split()
            if words[:1] == [ident.encode()]:
                return words[1:2] == [b"ok"]

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


_helper: _Helper | None = None


def _shared_helper(nice: int) -> _Helper | None:
    """This process's helper, started on first use (and again if it died); None where none can start."""
    global _helper
    if _helper is not None and _helper.alive():
        _helper.lower_priority(nice)
        return _helper
    try:
        _helper = _Helper(nice)
    except OSError:
        _helper = None
    return _helper


@atexit.register
def _close_helper() -> None:
    if _helper is not None and _helper.alive() and _helper.proc.stdin is not None:
        _helper.proc.stdin.close()  # its end of file: it exits


class CurvesDrawer:
    """Draws a run's curves.png (or one figure of many runs) in a helper process.

    Importing matplotlib and laying out a first figure take longer than a short training run
    (~0.7 s here); the helper does that on the other core while the first run trains, then waits
    for run directories. ``draw`` hands one over and waits for the file, so the figure exists when
    ``train`` returns. Where the helper cannot start or fails, ``draw`` draws in this process.
    """

    def __init__(self, enabled: bool = True, nice: int = 0) -> None:
        """``nice``: how much lower than this process's the helper's CPU priority is (a helper
        started beside busy workers warms up on the cycles they leave idle, without slowing them)."""
        self.enabled = enabled
        self._helper = _shared_helper(nice) if BACKGROUND and enabled else None

    def draw(self, runs: Sequence[Path], out: Path, x: str = "episodes") -> Path | None:
        """The figure of ``runs`` into ``out``; None when this drawer is disabled."""
        helper, self._helper = self._helper, None
        if not self.enabled:
            return None
        request = {"runs": [str(Path(r).resolve()) for r in runs], "out": str(Path(out).resolve()), "x": x}
        if helper is not None and helper.alive() and helper.draw(request) and out.exists():
            return out
        return save_curves(runs, out, x=x)

    def close(self) -> None:
        """Done with the helper without drawing (the run failed); it stays for the process's next run."""
        self._helper = None


def _serve() -> None:
    """The helper's side of ``CurvesDrawer``: import and warm up, then draw each run it is given."""
    answer = sys.stdout
    sys.stdout = sys.stderr  # the pipe carries answers only
    import matplotlib

    matplotlib.use("Agg")
    import io

    import matplotlib.pyplot as plt

    # a throwaway figure with lines, text and a legend loads the fonts and the PNG writer now,
    # while the run trains, rather than after it
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))  # the curves' own shape
    for ax in (*axes, axes[2].twinx()):
        ax.plot([0, 1], label="warm-up")
        ax.set(title="warm-up", xlabel="x", ylabel="y")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.savefig(io.BytesIO(), format="png", dpi=110)
    plt.close(fig)
    for line in sys.stdin:
        request = json.loads(line)
        try:
            save_curves(request["runs"], request["out"], x=request["x"])
            status = "ok"
        except Exception:  # noqa: BLE001 - the caller draws it itself, and shows the error there
            status = "failed"
        answer.write(f"{request['id']} {status}\n")
        answer.flush()
