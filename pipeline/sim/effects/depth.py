"""``depth``: exact z-depth of the object (the camera-frame z of the first hit), 0 elsewhere."""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import SimConfigError
from .registry import register


@dataclass
class DepthConfig:
    format: str = "png"  # png: uint16 millimetres | npy: float32 metres (world units)

    def __post_init__(self):
        if self.format not in ("png", "npy"):
            raise SimConfigError(f"scene.params.depth.format must be png or npy, got {self.format!r}")


@register("depth", DepthConfig, makes={"depth"})
def apply(seq, cfg: DepthConfig, rng) -> None:
    for frame in seq.frames:
        frame.depth = frame.hits.zdepth
    seq.depth_format = cfg.format
