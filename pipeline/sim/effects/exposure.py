"""``exposure``: gain in stops, constant plus a smooth auto-exposure drift; highlights clip.

Needs ``image``; changes only it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..walks import smooth_walk
from .registry import register


@dataclass
class ExposureConfig:
    ev: float = 0.0  # stops for every frame
    drift_ev: float = 0.3  # amplitude of the per-frame drift, stops
    smoothness: float = 0.1  # of the drift, in fractions of the sequence


@register("exposure", ExposureConfig, needs={"image"})
def apply(seq, cfg: ExposureConfig, rng) -> None:
    stops = cfg.ev + cfg.drift_ev * smooth_walk(rng, len(seq.frames), cfg.smoothness)[:, 0]
    for frame, s in zip(seq.frames, stops):
        frame.image = np.clip(frame.image * np.float32(2.0 ** s), 0.0, 1.0)
    seq.notes["exposure"] = {"stops": [round(float(s), 4) for s in stops]}
