"""``mask``: the object's silhouette, exactly the pixels whose ray hits the mesh."""
from __future__ import annotations

from dataclasses import dataclass

from .registry import register


@dataclass
class MaskConfig:
    pass


@register("mask", MaskConfig, makes={"mask"})
def apply(seq, cfg: MaskConfig, rng) -> None:
    for frame in seq.frames:
        frame.mask = frame.hits.hit.copy()
