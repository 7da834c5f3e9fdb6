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


if __name__ == "__main__":
    print(describe())
