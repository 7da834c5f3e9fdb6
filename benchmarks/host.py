"""Which machine a benchmark ran on, in one line for its results.

The hosts this project's machines are drawn from differ: on a Zen 2 EPYC at 2.25 GHz with AVX2
the same MuJoCo env steps at half the rate it did on another host, and an arithmetic-bound
trainer (ascent's compiled step) loses more than an interpreter-bound one (SB3's), so a ratio is
only comparable with one measured on the same kind of CPU.
"""

from __future__ import annotations

import os
import platform
from pathlib import Path


def describe() -> str:
    """e.g. 'AMD EPYC (x86 family 23 model 49), 2 cores, AVX2, 2,246 MHz'."""
    fields: dict[str, str] = {}
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
    name = fields.get("model name") or platform.processor() or platform.machine()
    parts = [name]
    if "cpu family" in fields:
        parts[0] += f" (x86 family {fields['cpu family']} model {fields.get('model', '?')})"
    parts.append(f"{os.cpu_count()} cores")
    flags = set(fields.get("flags", "").split())
    simd = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "AVX" if "avx" in flags else ""
    if simd:
        parts.append(simd)
    if "cpu MHz" in fields:
        parts.append(f"{float(fields['cpu MHz']):,.0f} MHz")
    return ", ".join(parts)


def cpu_ticks() -> tuple[int, int] | None:
    """(stolen, all) CPU ticks of the whole machine since boot, from /proc/stat; None elsewhere.
    Stolen ticks are those the hypervisor gave to another guest while this one wanted to run."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


def stolen_since(start: tuple[int, int] | None) -> str:
    """', N% of CPU time stolen by the host' over the time since ``start`` (``cpu_ticks()``), or ''.
    A parallel trainer needs both cores: a host that takes a third of them away shrinks its lead."""
    end = cpu_ticks()
    if start is None or end is None or end[1] <= start[1]:
        return ""
    return f", {100 * (end[0] - start[0]) / (end[1] - start[1]):.0f}% of CPU time stolen by the host"


if __name__ == "__main__":
    print(describe())
