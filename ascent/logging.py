"""Run files (episodes.csv, updates.csv, always) and the console progress line."""

from __future__ import annotations

import csv
import os
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from ascent.files import atomic_write

__all__ = ["CsvLog", "Progress", "counted", "read_csv", "truncate_csv"]


def counted(n: int, noun: str) -> str:
    """``n`` and the noun, singular for one: '1 update', '2,048 steps'."""
    return f"{n:,} {noun}{'' if n == 1 else 's'}"


class CsvLog:
    """Append-only CSV with a fixed header, flushed after every write so a crash loses nothing
    already reported. Columns come from the first row unless the file already has a header."""

    def __init__(self, path: Path, columns: list[str] | None = None) -> None:
        self.path = path
        self.columns = columns
        if path.exists() and path.stat().st_size > 0:
            with open(path, newline="") as f:
                self.columns = next(csv.reader(f))
        self._file: TextIO = open(path, "a", newline="")
        self._writer = csv.writer(self._file)  # into the file's buffer; write() flushes it
        if self.columns is not None and path.stat().st_size == 0:
            self._write_line(self.columns)

    def _write_line(self, values: list[Any]) -> None:
        self._writer.writerow(values)

    def write(self, rows: list[dict[str, Any]]) -> None:
        if not rows:
            return
        if self.columns is None:
            self.columns = list(rows[0])
            self._write_line(self.columns)
        for row in rows:
            self._write_line([_fmt(row.get(c, "")) for c in self.columns])
        self._file.flush()

    def sync(self) -> None:
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()


def _fmt(v: Any) -> Any:
    return repr(v) if isinstance(v, float) else v


def read_csv(path: Path) -> dict[str, list[float]]:
    """Columns of a numeric CSV as lists of floats (empty cells become nan)."""
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            return {}
        cols: dict[str, list[float]] = {h: [] for h in header}
        for row in reader:
            if len(row) != len(header):
                continue  # a row cut short by a crash
            for h, v in zip(header, row):
                cols[h].append(float(v) if v not in ("", None) else float("nan"))
    return cols


def truncate_csv(path: Path, rows: int) -> None:
    """Keep the header and the first ``rows`` data rows (resume drops rows after the checkpoint)."""
    if not path.exists():
        return
    with open(path, newline="") as f:
        lines = f.readlines()
    keep = lines[: rows + 1]
    if keep and not keep[-1].endswith("\n"):
        keep = keep[:-1]
    atomic_write(path, "".join(keep).encode())


class Progress:
    """One status line: rewritten in place on a terminal, a line every few seconds elsewhere."""

    def __init__(self, enabled: bool = True, stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = self.stream.isatty() or _in_notebook()  # Jupyter renders "\r" as an in-place update
        self._last = 0.0
        self._every = 0.2 if self.tty else 5.0
        self._line = ""

    def update(self, steps: int, total: int, episodes: int | list[int], avg100: float | None, sps: float,
               force: bool = False, total_episodes: int = 0) -> None:
        """``episodes``: the count so far, or each seed's count in a multi-seed run."""
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self._last < self._every:
            return
        self._last = now
        seeds = len(episodes) if isinstance(episodes, list) else 1
        count = min(episodes) if isinstance(episodes, list) and episodes else int(episodes)  # type: ignore[arg-type]
        frac = min(max(steps / max(total, 1), count / total_episodes if total_episodes else 0.0), 1.0)
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        avg = "  n/a" if avg100 is None else f"{avg100:7.1f}"
        if isinstance(episodes, list):
            shown = f"episodes/seed {min(episodes):,d}-{max(episodes):,d}" if episodes else "episodes/seed 0"
        else:
            shown = f"episodes {episodes:>6,d}"
        line = (f"[{bar}] steps {steps:>9,d}  {shown}  avg100 {avg}  {sps:>9,.0f} steps/s  "
                f"ETA {_eta(steps, total, count, total_episodes, sps, seeds)}")
        if line == self._line:  # a forced final line that the last one already said
            return
        self._line = line
        if self.tty:
            self.stream.write("\r" + line)
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _eta(steps: int, total: int, episodes: int, total_episodes: int, sps: float, seeds: int) -> str:
    """Time left at the current rate to whichever budget comes first (a target may stop it sooner);
    ``sps`` counts every seed's steps, ``steps`` and ``episodes`` one seed's."""
    rate = sps / max(seeds, 1)
    if rate <= 0 or steps <= 0:
        return "--"
    left = [(total - steps) / rate] if 0 < total < 2**60 else []
    if total_episodes and episodes:
        left.append((total_episodes - episodes) * (steps / rate) / episodes)
    if not left:
        return "--"
    seconds = max(min(left), 0.0)
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{int(seconds // 60)}:{int(seconds % 60):02d}"


def _in_notebook() -> bool:
    shell = sys.modules.get("IPython")
    if shell is None:
        return False
    try:
        ip = shell.get_ipython()  # type: ignore[attr-defined]
    except AttributeError:
        return False
    return ip is not None and type(ip).__name__ == "ZMQInteractiveShell"
