"""``background``: what the pixels the object misses show.

Optionally a textured horizontal plane first (a square table top, or an infinite ground
plane), with the object's shadow from the scene's light; beyond it ``far``: nothing
(black), a solid colour, or a panorama of real photographs at infinity, which turns with
the camera as PMO's backgrounds do. Needs ``image``; changes only non-object pixels.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from ..errors import SimConfigError
from ..textures import Panorama, Texture, photo
from .registry import register


@dataclass
class PlaneConfig:
    height: float = 0.0  # world y of the plane
    centre: list[float] = field(default_factory=lambda: [0.0, 0.0])  # world (x, z)
    half_extent: Optional[float] = 1.5  # square table top; null: an infinite ground plane
    texture: str = "gravel"
    tile: float = 3.0  # world units per repeat of the texture
    tint: list[float] = field(default_factory=lambda: [1.0, 1.0, 1.0])
    shadow: float = 0.5  # light lost where the object blocks it; 0: no shadow rays


@dataclass
class BackgroundConfig:
    far: str = "panorama"  # none | solid | panorama
    color: list[float] = field(default_factory=lambda: [0.5, 0.5, 0.5])  # far = solid
    photos: list[str] = field(default_factory=lambda: ["rocket", "coffee", "chelsea", "astronaut",
                                                       "immunohistochemistry"])
    azimuth_deg: float = 0.0  # turns the panorama about world y
    plane: Optional[PlaneConfig] = None

    def __post_init__(self):
        if self.far not in ("none", "solid", "panorama"):
            raise SimConfigError(f"scene.params.background.far must be none, solid or panorama, got {self.far!r}")


def _plane_hits(cfg: PlaneConfig, origin: np.ndarray, dirs: np.ndarray):
    """Ray parameters t [N] (inf where the plane is missed) and the hit points [N, 3]."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (cfg.height - origin[1]) / dirs[:, 1]
    t = np.where(np.isfinite(t) & (t > 0), t, np.inf)
    p = origin + np.where(np.isfinite(t), t, 0.0)[:, None] * dirs
    if cfg.half_extent is not None:
        off = np.abs(p[:, [0, 2]] - np.asarray(cfg.centre))
        t = np.where((off <= cfg.half_extent).all(1), t, np.inf)
    return t, p


def _plane_colours(seq, cfg: PlaneConfig, tex: Texture, i: int, t, p, dirs, dz) -> np.ndarray:
    texels_per_unit = tex.shape[1] / cfg.tile
    fx = float(seq.cameras.K[i, 0])
    # As for the object (color._footprint): the plane's normal is y.
    foot = t * dz ** 2 / fx / np.sqrt(np.maximum(np.abs(dirs[:, 1]), 0.05)) * texels_per_unit
    x = (p[:, 0] - cfg.centre[0]) * texels_per_unit + tex.shape[1] / 2
    z = (p[:, 2] - cfg.centre[1]) * texels_per_unit + tex.shape[0] / 2
    colour = tex.sample(x, z, foot) * np.asarray(cfg.tint)
    if cfg.shadow > 0:
        to_light = np.asarray(seq.scene.light.direction, dtype=np.float64)
        to_light = np.broadcast_to(to_light / np.linalg.norm(to_light), p.shape)
        # Start shadow rays just above the plane so they do not hit it at t = 0.
        lifted = p + np.array([0.0, 1e-4, 0.0])
        colour[seq.caster.occluded(lifted, to_light)] *= 1.0 - cfg.shadow
    return colour


@register("background", BackgroundConfig, needs={"image"})
def apply(seq, cfg: BackgroundConfig, rng) -> None:
    panorama = Panorama(tuple(cfg.photos), cfg.azimuth_deg) if cfg.far == "panorama" else None
    plane_tex = Texture(photo(cfg.plane.texture)) if cfg.plane is not None else None
    for i, frame in enumerate(seq.frames):
        h = frame.hits
        miss = ~h.hit
        dirs, dz = h.dirs[miss], h.dz[miss]
        colour = np.zeros((len(dirs), 3))
        on_plane = np.zeros(len(dirs), dtype=bool)
        if plane_tex is not None:
            t, p = _plane_hits(cfg.plane, h.origin, dirs)
            on_plane = np.isfinite(t)
            colour[on_plane] = _plane_colours(seq, cfg.plane, plane_tex, i, t[on_plane], p[on_plane],
                                              dirs[on_plane], dz[on_plane])
            visible = frame.visible_t[miss]
            visible[on_plane] = t[on_plane]
            frame.visible_t[miss] = visible
        far = ~on_plane
        if cfg.far == "solid":
            colour[far] = cfg.color
        elif panorama is not None:
            # Angular size of a pixel off the optical axis: cos^2 / f.
            fx = float(seq.cameras.K[i, 0])
            colour[far] = panorama.sample(dirs[far], dz[far] ** 2 / fx)
        frame.image[miss] = colour.astype(np.float32)
