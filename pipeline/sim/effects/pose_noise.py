"""``pose_noise``: perturbed cameras in cameras.json, as an imperfect tracker would give.

The truth stays in gt/cameras.json. Rotation: a random axis, angle ~ N(0, rotation_deg);
translation ~ N(0, translation) per axis in the camera frame; focal lengths scaled by
1 + N(0, focal_rel). Needs the cameras to be written (scene.cameras = given).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from .registry import register


@dataclass
class PoseNoiseConfig:
    rotation_deg: float = 1.0
    translation: float = 0.02  # world units
    focal_rel: float = 0.0


@register("pose_noise", PoseNoiseConfig, needs={"poses"})
def apply(seq, cfg: PoseNoiseConfig, rng) -> None:
    cams = seq.written_cameras
    B = cams.B
    axis = rng.standard_normal((B, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.deg2rad(cfg.rotation_deg) * rng.standard_normal((B, 1))
    delta = np.concatenate([axis * angle, cfg.translation * rng.standard_normal((B, 3))], axis=1)
    noisy = cams.updated(torch.as_tensor(delta, dtype=cams.R.dtype))
    focal = 1.0 + cfg.focal_rel * rng.standard_normal((B, 1))
    K = noisy.K.clone()
    K[:, :2] *= torch.as_tensor(focal, dtype=K.dtype)
    seq.written_cameras = replace(noisy, K=K)
