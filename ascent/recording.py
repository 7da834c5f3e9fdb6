"""Everything a run records, behind one object: episodes.csv, updates.csv, evaluations.csv (with
``eval_every``), the progress line and, optionally, TensorBoard and W&B. The loop hands it
finished episodes and each update's metrics."""

from __future__ import annotations

import collections
import math
from pathlib import Path
from typing import Any

import numpy as np

from ascent.checkpoint import Counters
from ascent.errors import AscentError
from ascent.logging import CsvLog, Progress, read_csv

__all__ = ["Recorder"]

EPISODE_COLUMNS = ["step", "episode", "return", "length", "time"]
EVALUATION_COLUMNS = ["step", "update", "time", "mean_return", "std_return", "episodes"]


class Recorder:
    """The run's records; ``avg100`` is the mean of the last 100 episode returns (None before 100)."""

    def __init__(self, run_dir: Path, cfg: Any, show_progress: bool, log_every: int, resuming: bool) -> None:
        self.cfg, self.log_every = cfg, log_every
        self.recent: collections.deque[float] = collections.deque(maxlen=100)
        self.returns: list[float] = []
        if resuming:
            self.returns = list(read_csv(run_dir / "episodes.csv").get("return", []))
            self.recent.extend(self.returns[-100:])
        self.avg100: float | None = self._average()
        self.episodes = CsvLog(run_dir / "episodes.csv", EPISODE_COLUMNS)
        self.updates = CsvLog(run_dir / "updates.csv")
        self.run_dir = run_dir
        self.evaluations: CsvLog | None = None  # opened at the first evaluation: a run without them has no file
        self.bar = Progress(enabled=show_progress)
        self.tb = _tensorboard(run_dir) if cfg.tensorboard else None
        self.wandb = _wandb(run_dir, cfg, resuming) if cfg.wandb else None

    def recent_mean(self) -> float | None:
        """The mean of the last (up to) 100 returns; None before the first episode ends."""
        return math.fsum(self.recent) / len(self.recent) if self.recent else None

    def _average(self) -> float | None:
        return math.fsum(self.recent) / 100 if len(self.recent) == 100 else None

    def record(self, counters: Counters, step0: int, finished: list[tuple[float, int]],
               metrics: dict[str, float]) -> None:
        """One update: the episodes that ended in its rollout (return, length) and its metrics."""
        rows = []
        for ret, length in finished:
            counters.episodes += 1
            self.recent.append(ret)
            self.returns.append(ret)
            rows.append({"step": step0 + length, "episode": counters.episodes, "return": ret, "length": length,
                         "time": round(counters.train_seconds, 4)})
        self.episodes.write(rows)
        if rows:  # the average moves only when an episode ends
            self.avg100 = self._average()
        sps = counters.steps / max(counters.train_seconds, 1e-9)
        if counters.updates % self.log_every == 0:
            self.updates.write([{"update": counters.updates, "step": counters.steps, "episode": counters.episodes,
                                 "time": round(counters.train_seconds, 4), "train/steps_per_second": round(sps, 1),
                                 "rollout/avg100": self.avg100 if self.avg100 is not None else float("nan"),
                                 **metrics}])
        self.bar.update(counters.steps, self.cfg.total_steps, counters.episodes, self.avg100, sps,
                        total_episodes=self.cfg.total_episodes)
        if self.tb is not None:
            for row in rows:
                self.tb.add_scalar("episode/return", row["return"], row["step"])
                self.tb.add_scalar("episode/length", row["length"], row["step"])
            for key, value in {**metrics, "train/steps_per_second": sps}.items():
                self.tb.add_scalar(key, value, counters.steps)
        if self.wandb is not None:
            row = {**metrics, "train/steps_per_second": sps, "rollout/episodes": counters.episodes}
            if self.avg100 is not None:
                row["rollout/avg100"] = self.avg100
            if rows:
                row["episode/return"] = sum(r["return"] for r in rows) / len(rows)
            self.wandb.log(row, step=counters.steps)

    def record_evaluation(self, counters: Counters, returns: list[float]) -> float:
        """One evaluation of the policy after this update (``eval_every``): a row of
        evaluations.csv (made at the first one), and eval/mean_return to TensorBoard and W&B;
        returns the mean return."""
        mean, std = float(np.mean(returns)), float(np.std(returns))
        if self.evaluations is None:
            self.evaluations = CsvLog(self.run_dir / "evaluations.csv", EVALUATION_COLUMNS)
        self.evaluations.write([{"step": counters.steps, "update": counters.updates,
                                 "time": round(counters.train_seconds, 4), "mean_return": mean, "std_return": std,
                                 "episodes": len(returns)}])
        if self.tb is not None:
            self.tb.add_scalar("eval/mean_return", mean, counters.steps)
        if self.wandb is not None:
            self.wandb.log({"eval/mean_return": mean}, step=counters.steps)
        return mean

    def sync(self) -> None:
        """Flush the CSVs to disk (before a checkpoint names their row counts)."""
        self.episodes.sync()
        self.updates.sync()
        if self.evaluations is not None:
            self.evaluations.sync()

    def close(self, counters: Counters) -> None:
        recent = math.fsum(self.recent) / len(self.recent) if self.recent else None
        self.bar.update(counters.steps, self.cfg.total_steps, counters.episodes, recent,
                        counters.steps / max(counters.train_seconds, 1e-9), force=True,
                        total_episodes=self.cfg.total_episodes)
        self.bar.close()
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()
        self.sync()
        self.release()

    def release(self) -> None:
        """Close the run's files; alone (no closing report) where the run ends in an error, so that
        a failed run in a notebook leaves no file open (closing twice is harmless)."""
        for log in (self.episodes, self.updates, self.evaluations):
            if log is not None:
                log.close()
        if self.tb is not None:
            self.tb.close()


def _tensorboard(run_dir: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        raise AscentError("--tensorboard needs TensorBoard: pip install 'ascent[tensorboard]'") from None
    return SummaryWriter(str(run_dir / "tb"))


def _wandb(run_dir: Path, cfg: Any, resuming: bool) -> Any:
    """A Weights & Biases run in ``RUN_DIR/wandb`` with the config; its id is the run directory's,
    so a resumed run continues the same W&B run. WANDB_MODE=offline keeps it on disk."""
    try:
        import wandb
    except ImportError:
        raise AscentError("--wandb needs Weights & Biases: pip install 'ascent[wandb]'") from None
    import hashlib

    from ascent.config import to_dict

    run_id = hashlib.sha256(str(run_dir.resolve()).encode()).hexdigest()[:16]
    return wandb.init(project=cfg.wandb_project or "ascent", dir=str(run_dir), id=run_id,
                      name=run_dir.name, config=to_dict(cfg), resume="allow" if resuming else None,
                      reinit=True)
