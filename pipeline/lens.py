"""Lens distortion: OpenCV's radial-tangential model, shared by every frame of one video.

Coefficients are ``[k1, k2, p1, p2, k3]`` (OpenCV's order) on normalised camera
coordinates, so they do not change when an image is resized. A distorted pixel shows the
point whose normalised coordinates ``x`` satisfy ``x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) +
tangential(p1, p2)``. The pipeline undistorts once, after poses, into a pinhole camera with
the same K, so everything after it (masks, depth, the renderer) stays pinhole.

K here is ours, ``(fx, fy, cx, cy)`` with pixel centres at ``i + 0.5``; OpenCV puts them at
integers, hence the half-pixel shift in ``cv_matrix``.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import InputError

# COLMAP camera models with the order of their parameters after the intrinsics: how each
# maps onto OpenCV's [k1, k2, p1, p2, k3]. (SIMPLE_RADIAL / RADIAL share one focal length.)
COLMAP_MODELS = {
    "PINHOLE": ("fx fy cx cy", ()),
    "SIMPLE_PINHOLE": ("f cx cy", ()),
    "SIMPLE_RADIAL": ("f cx cy", ("k1",)),
    "RADIAL": ("f cx cy", ("k1", "k2")),
    "OPENCV": ("fx fy cx cy", ("k1", "k2", "p1", "p2")),
    "FULL_OPENCV": ("fx fy cx cy", ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
}
CAMERA_MODELS = {"pinhole": "PINHOLE", "simple_radial": "SIMPLE_RADIAL", "radial": "RADIAL", "opencv": "OPENCV"}
ORDER = ("k1", "k2", "p1", "p2", "k3")


def coefficients(named: dict) -> np.ndarray | None:
    """``{"k1": .., "p2": ..}`` -> [5] in OpenCV's order; None when all are zero."""
    d = np.array([float(named.get(k, 0.0)) for k in ORDER])
    return d if np.any(d != 0) else None


def from_colmap(model: str, params, where: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """A COLMAP camera's ``model`` name and ``params`` -> (K [4], distortion [5] or None)."""
    if model not in COLMAP_MODELS:
        raise InputError(where, f"COLMAP camera model {model} is not supported (use one of {', '.join(COLMAP_MODELS)})")
    head, extra = COLMAP_MODELS[model]
    p = [float(v) for v in params]
    n = len(head.split())
    if model == "FULL_OPENCV" and any(p[n + 5:]):
        raise InputError(where, "FULL_OPENCV with k4..k6 (rational model) is not supported")
    K = np.array(p[:4]) if n == 4 else np.array([p[0], p[0], p[1], p[2]])
    return K, coefficients(dict(zip(extra, p[n:])))


def colmap_params(model: str, K: np.ndarray, distortion: np.ndarray | None) -> list[float]:
    """The parameters of COLMAP ``model`` for K [4] and OpenCV coefficients (initial values)."""
    head, extra = COLMAP_MODELS[model]
    d = dict(zip(ORDER, distortion if distortion is not None else np.zeros(5)))
    if head == "f cx cy":
        intr = [(K[0] + K[1]) / 2, K[2], K[3]]
    else:
        intr = list(K)
    return [float(v) for v in intr] + [float(d.get(k, 0.0)) for k in extra]


def cv_matrix(K) -> np.ndarray:
    """Our K (fx, fy, cx, cy) as OpenCV's 3x3 camera matrix (pixel centres at integers)."""
    fx, fy, cx, cy = (float(v) for v in K)
    return np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1]])


def distort_points(xy: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Normalised undistorted coordinates [..., 2] -> distorted ones (the forward model)."""
    k1, k2, p1, p2, k3 = d
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    return np.stack([x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
                     y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y], -1)


def undistort_pixels(uv: np.ndarray, K, d: np.ndarray) -> np.ndarray:
    """Pixel coordinates [N, 2] of the distorted image (our convention) -> the normalised
    undistorted coordinates [N, 2] of the rays they see (the inverse model, iterated to
    1e-12)."""
    Kc = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1]], dtype=np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    out = cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), Kc, np.asarray(d, np.float64), criteria=crit)
    return out.reshape(-1, 2)


def undistort_maps(K, d: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps [H, W] that undistort an image of ``size`` (W, H) into the pinhole
    camera with the same K."""
    Kc = cv_matrix(K)
    return cv2.initUndistortRectifyMap(Kc, np.asarray(d, np.float64), None, Kc, tuple(size), cv2.CV_32FC1)


def undistorter(K, d: np.ndarray, size: tuple[int, int]):
    """``fix(img, kind)``: ``undistort`` for an image [H, W, ...] of any size, with K [4]
    (given at ``size`` (W, H)) scaled to the image's own; the maps are built once a size.
    Undistort at the largest size at hand, then downsize: a mask resampled at the fit's
    size loses about a fifth of a pixel along its outline, and thin parts with it
    (docs/reconstruction.md, "Lens distortion")."""
    maps: dict = {}

    def fix(img: np.ndarray, kind: str) -> np.ndarray:
        h, w = img.shape[:2]
        if (w, h) not in maps:
            s = np.array([w / size[0], h / size[1], w / size[0], h / size[1]])
            maps[(w, h)] = undistort_maps(np.asarray(K, np.float64) * s, d, (w, h))
        return undistort(img, maps[(w, h)], kind)
    return fix


def undistort(img: np.ndarray, maps, kind: str) -> np.ndarray:
    """One image [H, W, ...] through ``undistort_maps``: ``kind`` image (bilinear), mask
    (bool; bilinear then > 0.5) or depth (nearest: depths of different surfaces must not
    mix). Pixels that see outside the distorted image are background / missing (0)."""
    mx, my = maps
    if kind == "image":
        return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if kind == "mask":
        return cv2.remap(img.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT) > 0.5
    if kind == "depth":
        return cv2.remap(np.nan_to_num(img.astype(np.float32)), mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
    raise ValueError(kind)
