"""``depth_sparsity``: keep dense depth, a percentage of the valid pixels, or N of them.

As in DIST's sparse-depth table (dense, 50%, 10%, 100, 50, 20 points); the rest become
missing (0). Exactly round(p * valid) or min(N, valid) pixels survive in every frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import SimConfigError
from .registry import register


@dataclass
class DepthSparsityConfig:
    keep: Any = "dense"  # "dense" | "<p>%" (e.g. "10%") | N points (int, e.g. 100)

    def __post_init__(self):
        keep_count(self.keep, 0)  # reject a malformed value before rendering


def keep_count(keep, valid: int) -> int:
    """How many of ``valid`` pixels ``keep`` retains."""
    if isinstance(keep, str) and keep == "dense":
        return valid
    if isinstance(keep, str) and keep.endswith("%"):
        try:
            p = float(keep[:-1])
        except ValueError:
            p = -1.0
        if 0 <= p <= 100:
            return int(round(p / 100 * valid))
    elif isinstance(keep, int) and not isinstance(keep, bool) and keep >= 0:
        return min(keep, valid)
    raise SimConfigError(f"scene.params.depth_sparsity.keep must be 'dense', '<p>%' or a point count, got {keep!r}")


@register("depth_sparsity", DepthSparsityConfig, needs={"depth"})
def apply(seq, cfg: DepthSparsityConfig, rng) -> None:
    kept = []
    for frame in seq.frames:
        flat = frame.depth.reshape(-1).copy()
        valid = np.flatnonzero(flat > 0)
        n = keep_count(cfg.keep, len(valid))
        chosen = rng.choice(valid, size=n, replace=False)
        sparse = np.zeros_like(flat)
        sparse[chosen] = flat[chosen]
        frame.depth = sparse.reshape(frame.depth.shape)
        kept.append(int(n))
    seq.notes["depth_sparsity"] = {"kept": kept}
