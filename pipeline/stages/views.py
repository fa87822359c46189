"""What several stages do with views: pick them, score them, and draw on them."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

import dist_core as dc

from ..formats import read_frame, read_frame_index


def spread(n: int, k: int) -> np.ndarray:
    """``k`` indices spread evenly over ``range(n)`` (all of them when ``k >= n``): the views
    a stage looks at, the same ones every time."""
    return np.linspace(0, n - 1, min(n, k)).round().astype(int)


def masks_at(masks: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    """Masks [N, H, W] -> bool tensor [N, *size]: a pixel is object where most of its area is."""
    m = torch.tensor(masks, dtype=torch.float32)[:, None]
    return torch.nn.functional.interpolate(m, size=tuple(size), mode="area")[:, 0] > 0.5


def mesh_silhouettes(caster, cams: dc.Camera, scale: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Silhouettes [B, H, W] bool of the canonical mesh in ``caster`` (``lin.Raycaster``) placed
    in the world by the similarity x_w = scale R x_c + t, seen by ``cams``: each pixel's world
    ray mapped into the canonical frame (x_c = R^T (x_w - t) / scale; directions stay unit),
    so one mesh serves every similarity."""
    o, d, _ = cams.to(dtype=torch.float64).rays()
    o, d = o.reshape(-1, 3).cpu().numpy(), d.reshape(-1, 3).cpu().numpy()
    face, _, _ = caster.cast((o - t) @ R / scale, d @ R)
    return (face >= 0).reshape(cams.B, *cams.size)


def backdrop(workdir: Path, name: str) -> np.ndarray:
    """What a picture of frame ``name`` is drawn on [H, W, 3] BGR: the ingested frame, or
    black where the input has no colour (depth or masks alone)."""
    index = read_frame_index(workdir)
    return read_frame(workdir, name) if index.colour else np.zeros((index.height, index.width, 3), np.uint8)


def overlay(frame: np.ndarray, hit: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """``frame`` [H, W, 3] BGR with the rendered silhouette ``hit`` [H, W] tinted green and the
    observed ``mask``'s outline in red."""
    out = frame.copy()
    out[hit] = (0.45 * out[hit] + 0.55 * np.array([60, 200, 60])).astype(np.uint8)
    if mask is not None:
        edge = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        out[edge] = (0, 0, 255)
    return out
