"""``color``: the object's albedo, from a photo texture, per-part colours or one colour.

Textures are mapped triplanarly in the canonical frame (meshes carry no UVs), so the
pattern is fixed to the surface and every view sees the same texel at the same point.
Makes ``image``: the albedo on object pixels, black elsewhere.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

import dist_core as dc

from ..errors import SimConfigError
from ..textures import Texture, photo
from .registry import register


@dataclass
class ColorConfig:
    mode: str = "texture"  # texture | parts | solid
    texture: str = "brick"  # a scikit-image photo (textures.PHOTOS)
    tile: float = 0.5  # canonical units per repeat of the texture
    tint: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])
    parts: int = 6  # parts mode: the surface split into this many patches
    palette: list[list[float]] = field(default_factory=lambda: [
        [0.80, 0.25, 0.20], [0.20, 0.45, 0.80], [0.90, 0.75, 0.20],
        [0.25, 0.65, 0.35], [0.60, 0.35, 0.70], [0.85, 0.50, 0.25],
    ])
    solid: list[float] = field(default_factory=lambda: [0.7, 0.7, 0.7])

    def __post_init__(self):
        if self.mode not in ("texture", "parts", "solid"):
            raise SimConfigError(f"scene.params.color.mode must be texture, parts or solid, got {self.mode!r}")


def _footprint(seq, i: int, frame) -> np.ndarray:
    """World size of each object pixel on the surface [N] (grazing angles stretch it)."""
    h = frame.hits
    m = h.hit
    n = seq.mesh.face_normals[h.face[m]]
    cos = np.abs((n * h.dirs[m]).sum(-1))
    fx = float(seq.cameras.K[i, 0])
    # A pixel spans cos^2 / f radians off-axis; of the two axes of its footprint, stretched
    # by 1 / cos(incidence) along one, the geometric mean: sharp, yet not aliased.
    return h.t[m] * h.dz[m] ** 2 / fx / np.sqrt(np.maximum(cos, 0.05))


def _triplanar(seq, cfg: ColorConfig) -> Callable:
    tex = Texture(photo(cfg.texture))
    texels_per_unit = tex.shape[1] / cfg.tile
    normals_c = seq.mesh.face_normals @ seq.mesh.R  # world -> canonical (rotation only)
    tint = np.asarray(cfg.tint)

    def albedo(i, frame):
        h = frame.hits
        p = h.interpolate(seq.mesh.faces, seq.mesh.canonical)[h.hit] * texels_per_unit
        w = np.abs(normals_c[h.face[h.hit]]) ** 4
        w /= w.sum(1, keepdims=True)
        foot = _footprint(seq, i, frame) / seq.mesh.scale * texels_per_unit
        # Planes facing x, y, z; image rows run down, hence -y.
        out = (w[:, 0:1] * tex.sample(p[:, 2], -p[:, 1], foot)
               + w[:, 1:2] * tex.sample(p[:, 0], p[:, 2], foot)
               + w[:, 2:3] * tex.sample(p[:, 0], -p[:, 1], foot))
        return out * tint

    return albedo


def _parts(seq, cfg: ColorConfig, rng) -> Callable:
    """Flat colours on patches: each face takes the nearest of ``parts`` surface seeds."""
    mesh = seq.mesh
    seeds = dc.sample_surface(mesh.canonical, mesh.faces, cfg.parts, seed=int(rng.integers(2**31)))
    centroids = mesh.canonical[mesh.faces].mean(1)
    label = np.argmin(((centroids[:, None, :] - seeds[None]) ** 2).sum(-1), axis=1)
    colours = np.asarray(cfg.palette, dtype=np.float64)[label % len(cfg.palette)]
    return lambda i, frame: colours[frame.hits.face[frame.hits.hit]]


def _solid(cfg: ColorConfig) -> Callable:
    colour = np.asarray(cfg.solid, dtype=np.float64)
    return lambda i, frame: np.broadcast_to(colour, (int(frame.hits.hit.sum()), 3))


@register("color", ColorConfig, makes={"image"})
def apply(seq, cfg: ColorConfig, rng) -> None:
    modes = {"texture": lambda: _triplanar(seq, cfg), "parts": lambda: _parts(seq, cfg, rng),
             "solid": lambda: _solid(cfg)}
    albedo = modes[cfg.mode]()
    H, W = seq.size
    for i, frame in enumerate(seq.frames):
        frame.image = np.zeros((H, W, 3), dtype=np.float32)
        frame.image[frame.hits.hit] = albedo(i, frame)
