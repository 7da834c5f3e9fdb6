"""``ascent sweep``: every combination of a grid over K seeds, one run directory per trial.

Trials run as plain Ray tasks (one CPU each, as many at once as the cluster has) with
``backend="ray"``, or one after another in this process with ``backend="local"``. The sweep
directory holds ``<combination>/seed_<k>/`` run directories, ``sweep.json`` (the grid), and the
report of ``ascent report``: IQM, median and mean of the final return per combination with
stratified-bootstrap intervals, the probability of improvement, and the learning curves.
"""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path
from typing import Any

from ascent.errors import AscentError

__all__ = ["parse_grid", "sweep"]


def parse_grid(items: list[str]) -> dict[str, list[str]]:
    grid: dict[str, list[str]] = {}
    for item in items:
        if "=" not in item:
            raise AscentError(f"--grid expects key=v1,v2,..., got {item!r} (e.g. --grid lr=1e-3,3e-4)")
        key, values = item.split("=", 1)
        vals = [v.strip() for v in values.split(",") if v.strip()]
        if not vals:
            raise AscentError(f"--grid {key} has no values")
        grid[key.strip()] = vals
    return grid


def _name(combo: dict[str, str]) -> str:
    return "-".join(f"{k}={v}" for k, v in combo.items()).replace("/", "_") or "default"


def _trial(algo: str, env_id: str, combo: dict[str, str], seed: int, out: str, steps: int | None,
           overrides: dict[str, Any]) -> dict[str, Any]:
    import torch

    import ascent
    from ascent.train import share_cores

    torch.set_num_threads(1)
    previous = share_cores(1)  # a trial among others (on Ray): its update keeps to one core
    try:
        run = ascent.train(algo, env_id, seed=seed, steps=steps, out=out, overrides={**overrides, **combo},
                           progress=False, target=float("inf"))
    finally:
        share_cores(previous)  # the caller's own runs after a local sweep get their cores back
    return {"run_dir": str(run.run_dir), "avg100": run.avg100, "steps": run.steps}


def sweep(algo: str, env_id: str, grid: dict[str, list[str]], seeds: int, out: str | Path, *,
          steps: int | None = None, backend: str = "local", ray_address: str = "",
          overrides: dict[str, Any] | None = None) -> str:
    """Run the sweep; returns the report's Markdown (also written to ``out/report.md``)."""
    from ascent.config import make_config
    from ascent.report import report

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise AscentError(f"sweep directory {out} is not empty; choose another --out")
    if seeds < 1:
        raise AscentError(f"--seeds {seeds} must be at least 1")
    keys = list(grid)
    combos = [dict(zip(keys, values)) for values in itertools.product(*(grid[k] for k in keys))] or [{}]
    for combo in combos:  # every combination is checked before any trial starts
        make_config(algo, env_id, {**(overrides or {}), **combo})
    out.mkdir(parents=True, exist_ok=True)
    (out / "sweep.json").write_text(json.dumps({"algo": algo, "env_id": env_id, "grid": grid, "seeds": seeds,
                                                "steps": steps, "overrides": overrides or {}}, indent=1))
    trials = [(combo, seed, str(out / _name(combo) / f"seed_{seed}")) for combo in combos for seed in range(seeds)]
    if backend == "ray":
        from ascent.distributed.ray_collector import init_ray

        ray = init_ray(ray_address)
        task = ray.remote(num_cpus=1)(_trial)
        results = ray.get([task.remote(algo, env_id, c, s, d, steps, overrides or {}) for c, s, d in trials])
    else:
        results = []
        for c, s, d in trials:
            results.append(_trial(algo, env_id, c, s, d, steps, overrides or {}))
            print(f"trial {_name(c)} seed {s}: 100-episode average {results[-1]['avg100']}", file=sys.stderr)
    return report([out / _name(c) for c in combos], out=out)
