"""The one place a seed is derived from another: Ray workers, batched seeds' envs, a resumed run's
fresh episodes. Each use names what it seeds, so two uses never share a stream by accident."""

from __future__ import annotations

import numpy as np

__all__ = ["derive_seed"]


def derive_seed(root: int, *path: int | str) -> int:
    """A seed in [0, 2**32) for the stream ``path`` under ``root``; ``root`` itself for no path.

    ``SeedSequence`` spreads nearby roots and paths over unrelated streams (unlike ``root * 1000 + i``,
    under which seed 1's worker 0 and seed 0's worker 1000 collide)."""
    if not path:
        return int(root)
    key = [p if isinstance(p, int) else int.from_bytes(p.encode(), "little") % 2**32 for p in path]
    return int(np.random.SeedSequence(int(root), spawn_key=key).generate_state(1, np.uint32)[0])
