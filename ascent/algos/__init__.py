"""Algorithms: each module has Config, make_optimizers, estimate and update(policy, opts, batch, cfg, progress)."""

from __future__ import annotations

from types import ModuleType

from ascent.algos import a2c, ppo, reinforce, trpo

ALGORITHMS: dict[str, ModuleType] = {"reinforce": reinforce, "a2c": a2c, "ppo": ppo, "trpo": trpo}

__all__ = ["ALGORITHMS"]
