"""What effects read and change: the frames of a sequence and the cameras it writes.

An output stays None until an effect makes it, and the writer writes only what is not
None: a scene without ``color`` has no image, so no images/ directory.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from dist_core import Camera

from .config import SceneConfig
from .raycast import Hits, PlacedMesh, RayCaster


@dataclass
class Frame:
    name: str  # file stem, "000000"
    hits: Hits
    image: Optional[np.ndarray] = None  # [H, W, 3] float32, linear, 1 = white
    mask: Optional[np.ndarray] = None  # [H, W] bool, True = object
    depth: Optional[np.ndarray] = None  # [H, W] float32 z-depth in world units, 0 = missing
    # Distance along each ray to whatever the pixel shows (object or background plane, inf
    # for the distant panorama): the geometry motion blur reprojects. Not written.
    visible_t: Optional[np.ndarray] = None  # [H, W]

    def __post_init__(self):
        if self.visible_t is None:
            self.visible_t = self.hits.t.copy()


@dataclass
class Sequence:
    scene: SceneConfig
    mesh: PlacedMesh
    caster: RayCaster
    cameras: Camera  # the truth, float64; gt/cameras.json
    frames: list[Frame]
    out: Path
    # What cameras.json will hold: the truth unless pose_noise changes it.
    written_cameras: Optional[Camera] = None
    video: Optional[Path] = None  # set by the video effect; images/ is then not written
    depth_format: str = "png"  # set by the depth effect: png (uint16 mm) or npy (float m)
    notes: dict = field(default_factory=dict)  # effect name -> facts for meta.json
    # Set by lens_distortion: OpenCV's [k1, k2, p1, p2, k3] (gt/cameras.json states them) and
    # whether the input's cameras.json states them too.
    distortion: Optional[np.ndarray] = None
    distortion_stated: bool = False

    @property
    def size(self) -> tuple[int, int]:
        return self.cameras.size
