"""What the comparison benchmarks share at their end: the speed ratio's line, and appending a
section to their file in benchmarks/results/."""

from __future__ import annotations

import statistics
import time
from pathlib import Path

from host import describe


def heading(what: str) -> str:
    """A result section's heading: what ran, when, and on which host."""
    return f"\n## {what} ({time.strftime('%Y-%m-%d %H:%M')}, {describe()})\n"


def cell(runs: list[dict[str, float]], key: str, fmt: str = "{:.2f}", seeds: bool = False) -> str:
    """A table cell: the median of ``key`` over runs, and with ``seeds`` each run's value after it."""
    median = fmt.format(statistics.median(r[key] for r in runs))
    return f"{median} ({', '.join(fmt.format(r[key]) for r in runs)})" if seeds else median


def ratio_line(label: str, ours: list[dict[str, float]], theirs: list[dict[str, float]]) -> str:
    """'<label>, training steps/s: **median**x (per seed ...).' for paired runs' ``steps_per_s``."""
    ratios = [a["steps_per_s"] / b["steps_per_s"] for a, b in zip(ours, theirs)]
    return (f"\n{label}, training steps/s: **{statistics.median(ratios):.2f}x** "
            f"(per seed {', '.join(f'{r:.2f}' for r in ratios)}).")


def append(name: str, title: str, text: str) -> None:
    """Print ``text`` and append it to benchmarks/results/``name``, which starts with ``title``."""
    print(text)
    out = Path(__file__).resolve().parent / "results" / name
    if not out.exists():
        out.write_text(f"# {title}\n")
    with out.open("a") as f:
        f.write(text)
