"""Smooth random walks: handheld camera paths, auto-exposure drift."""
from __future__ import annotations

import numpy as np


def smooth_walk(rng: np.random.Generator, n: int, smoothness: float, dims: int = 1) -> np.ndarray:
    """A random walk smoothed with a Gaussian, scaled to max |value| = 1: [n, dims].

    ``smoothness``: the Gaussian's sigma in fractions of ``n``.
    """
    from scipy.ndimage import gaussian_filter1d

    walk = np.cumsum(rng.standard_normal((n, dims)), axis=0)
    walk = walk - walk.mean(0)
    walk = gaussian_filter1d(walk, sigma=max(smoothness * n, 1e-3), axis=0, mode="nearest")
    return walk / np.maximum(np.abs(walk).max(0), 1e-12)
