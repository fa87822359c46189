"""Reconstruction metrics: Chamfer distance (DeepSDF / DIST protocol) and IoU."""
from __future__ import annotations

import numpy as np
import torch

__all__ = ["chamfer", "chamfer_meshes", "chamfer_parts", "iou"]


def _points(x, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().to(torch.float64).numpy()
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must be [N, 3], got shape {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{name} is empty: Chamfer distance is undefined")
    return a


def _mean_sq_nn(src: np.ndarray, dst: np.ndarray) -> float:
    """Mean over ``src`` of the squared distance to the nearest point of ``dst``."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(dst).query(src, k=1, workers=-1)
    # Recompute the squared distance from the matched point (no sqrt round trip).
    d2 = ((src - dst[idx]) ** 2).sum(axis=1)
    return float(d2.mean())


def chamfer(points_a, points_b) -> float:
    """Symmetric Chamfer distance, DeepSDF / DIST protocol.

    ``mean_a min_b |a - b|^2 + mean_b min_a |a - b|^2`` (squared Euclidean distances, mean
    per direction, the two directions summed; *not* scaled by 1000, callers do that).
    Accepts numpy arrays or torch tensors ``[N, 3]`` / ``[M, 3]``; computed in float64.
    Raises ``ValueError`` when either set is empty.
    """
    a = _points(points_a, "points_a")
    b = _points(points_b, "points_b")
    return _mean_sq_nn(a, b) + _mean_sq_nn(b, a)


def chamfer_parts(points_a, points_b) -> tuple[float, float]:
    """The two directions of ``chamfer``: (mean_a min_b |a - b|^2, mean_b min_a |a - b|^2).
    With a = a reconstruction and b = the truth: (accuracy, completeness)."""
    a = _points(points_a, "points_a")
    b = _points(points_b, "points_b")
    return _mean_sq_nn(a, b), _mean_sq_nn(b, a)


def chamfer_meshes(verts_a, faces_a, verts_b, faces_b, n_points: int = 30000, seed: int = 0, parts: bool = False):
    """Chamfer distance between two triangle meshes from ``n_points`` area-uniform surface
    samples on each (seeds ``seed`` and ``seed + 1``, so the two sample sets are independent);
    with ``parts``, its two directions (``chamfer_parts``) instead of their sum.
    """
    from .meshing import sample_surface

    pa = sample_surface(verts_a, faces_a, n_points, seed=seed)
    pb = sample_surface(verts_b, faces_b, n_points, seed=seed + 1)
    return chamfer_parts(pa, pb) if parts else chamfer(pa, pb)


def iou(mask_a, mask_b) -> float:
    """Intersection over union of two boolean occupancy masks of the same shape.

    Two empty masks give 1.0 (identical, empty occupancy).
    """
    def as_bool(m):
        if isinstance(m, torch.Tensor):
            m = m.detach().cpu().numpy()
        return np.asarray(m).astype(bool)

    a, b = as_bool(mask_a), as_bool(mask_b)
    if a.shape != b.shape:
        raise ValueError(f"mask shapes differ: {a.shape} vs {b.shape}")
    union = int(np.logical_or(a, b).sum())
    if union == 0:
        return 1.0
    return float(np.logical_and(a, b).sum()) / union
