"""``depth_noise``: sensor noise on valid depth, Gaussian plus depth-proportional, quantised.

Valid pixels stay valid (at least one quantum or 0.1 mm), so masks still match depth > 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .registry import register


@dataclass
class DepthNoiseConfig:
    sigma: float = 0.002  # metres, independent of depth
    sigma_rel: float = 0.005  # times the depth: structured-light and ToF noise grows with range
    quantum: float = 0.0  # metres; > 0 rounds depth to multiples of it (disparity steps)


@register("depth_noise", DepthNoiseConfig, needs={"depth"})
def apply(seq, cfg: DepthNoiseConfig, rng) -> None:
    floor = cfg.quantum if cfg.quantum > 0 else 1e-4
    for frame in seq.frames:
        d = frame.depth.astype(np.float64)
        valid = d > 0
        z = d[valid]
        z = z + rng.normal(0.0, cfg.sigma, z.shape) + rng.normal(0.0, 1.0, z.shape) * cfg.sigma_rel * z
        if cfg.quantum > 0:
            z = np.round(z / cfg.quantum) * cfg.quantum
        d[valid] = np.maximum(z, floor)
        frame.depth = d.astype(np.float32)
