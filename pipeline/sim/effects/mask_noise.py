"""``mask_noise``: a segmenter's boundary errors, as a random erosion or dilation per frame."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .registry import register


@dataclass
class MaskNoiseConfig:
    max_px: int = 2  # radius drawn per frame from [-max_px, max_px]: < 0 erodes, > 0 dilates


@register("mask_noise", MaskNoiseConfig, needs={"mask"})
def apply(seq, cfg: MaskNoiseConfig, rng) -> None:
    import cv2

    radii = rng.integers(-cfg.max_px, cfg.max_px + 1, size=len(seq.frames))
    for frame, r in zip(seq.frames, radii):
        if r == 0:
            continue
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * abs(int(r)) + 1,) * 2)
        op = cv2.dilate if r > 0 else cv2.erode
        frame.mask = op(frame.mask.astype(np.uint8), kernel).astype(bool)
    seq.notes["mask_noise"] = {"radii_px": [int(r) for r in radii]}
