"""Camera trajectories around a world-frame target: PMO orbits, handheld walks, single views.

Angles: azimuth about world +y, 0 at +z (where the canonical chair faces), growing toward
+x; elevation above the x-z plane. Every camera keeps world +y up in its image (OpenCV axes:
image y down) before the handheld roll is applied about its optical axis.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
import torch

from dist_core import Camera, so3_exp

from .config import IntrinsicsConfig, typed
from .errors import SimConfigError
from .walks import smooth_walk


@dataclass
class OrbitConfig:
    """PMO's synthetic sequences: every azimuth step at every elevation (72 frames)."""

    kind: str = "orbit"
    radius: float = 2.5
    elevations_deg: list[float] = field(default_factory=lambda: [15.0, 30.0, 45.0])
    azimuth_step_deg: float = 15.0
    azimuth_start_deg: float = 0.0
    frames: Optional[int] = None  # null: the full orbit; else its first N views


@dataclass
class HandheldConfig:
    """A smooth random walk around the target: azimuth sweep, elevation, distance, roll."""

    kind: str = "handheld"
    frames: int = 40
    radius: float = 2.2
    radius_jitter: float = 0.12  # relative amplitude of the distance walk
    elevation_deg: float = 30.0
    elevation_jitter_deg: float = 8.0
    azimuth_start_deg: float = -60.0
    azimuth_arc_deg: float = 120.0
    azimuth_jitter_deg: float = 4.0
    roll_jitter_deg: float = 4.0
    target_jitter: float = 0.05  # world units: where the hand points drifts too
    smoothness: float = 0.12  # Gaussian smoothing of the walks, in fractions of the sequence


@dataclass
class SingleConfig:
    kind: str = "single"
    radius: float = 2.0
    elevation_deg: float = 20.0
    azimuth_deg: float = 30.0


def _eyes(target: np.ndarray, radius, azimuth_deg, elevation_deg) -> np.ndarray:  # -> [B, 3]
    az, el = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    offset = np.stack([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)], -1)
    return target + np.asarray(radius, dtype=np.float64)[..., None] * offset


def _look_at(eyes, targets, intr: IntrinsicsConfig) -> Camera:
    # float64 so poses written to cameras.json round-trip to the digit.
    return Camera.look_at(torch.tensor(np.asarray(eyes)), torch.tensor(np.asarray(targets)), [0.0, 1.0, 0.0],
                          intr.K(), (intr.height, intr.width), dtype=torch.float64)


def orbit(cfg: OrbitConfig, target: np.ndarray, intr: IntrinsicsConfig, rng) -> Camera:
    steps = int(round(360.0 / cfg.azimuth_step_deg))
    az = cfg.azimuth_start_deg + cfg.azimuth_step_deg * np.arange(steps)
    el, az = np.meshgrid(np.asarray(cfg.elevations_deg, dtype=np.float64), az, indexing="ij")
    el, az = el.reshape(-1), az.reshape(-1)
    n = len(az) if cfg.frames is None else min(int(cfg.frames), len(az))
    eyes = _eyes(target, np.full(n, cfg.radius), az[:n], el[:n])
    return _look_at(eyes, target, intr)


def handheld(cfg: HandheldConfig, target: np.ndarray, intr: IntrinsicsConfig, rng) -> Camera:
    n = int(cfg.frames)
    if n < 1:
        raise SimConfigError("scene.trajectory.frames must be >= 1")
    walk = smooth_walk(rng, n, cfg.smoothness, dims=7)
    sweep = np.linspace(0.0, 1.0, n) if n > 1 else np.zeros(1)
    az = cfg.azimuth_start_deg + cfg.azimuth_arc_deg * sweep + cfg.azimuth_jitter_deg * walk[:, 0]
    el = cfg.elevation_deg + cfg.elevation_jitter_deg * walk[:, 1]
    radius = cfg.radius * (1.0 + cfg.radius_jitter * walk[:, 2])
    targets = target + cfg.target_jitter * walk[:, 3:6]
    cams = _look_at(_eyes(targets, radius, az, el), targets, intr)
    # Roll about the optical axis: x_c' = Rz x_c, so R' = Rz R and t' = Rz t.
    roll = torch.zeros(n, 3, dtype=torch.float64)
    roll[:, 2] = torch.as_tensor(np.deg2rad(cfg.roll_jitter_deg * walk[:, 6]))
    Rz = so3_exp(roll)
    return Camera(cams.K, Rz @ cams.R, (Rz @ cams.t[..., None])[..., 0], cams.size)


def single(cfg: SingleConfig, target: np.ndarray, intr: IntrinsicsConfig, rng) -> Camera:
    eyes = _eyes(target, np.array([cfg.radius]), np.array([cfg.azimuth_deg]), np.array([cfg.elevation_deg]))
    return _look_at(eyes, target[None], intr)


TRAJECTORIES: dict[str, tuple[type, Callable]] = {
    "orbit": (OrbitConfig, orbit),
    "handheld": (HandheldConfig, handheld),
    "single": (SingleConfig, single),
}


def trajectory_config(cfg: dict):
    kind = cfg.get("kind")
    if kind not in TRAJECTORIES:
        raise SimConfigError(f"scene.trajectory.kind must be one of {sorted(TRAJECTORIES)}, got {kind!r}")
    return typed(TRAJECTORIES[kind][0], cfg, "scene.trajectory")


def cameras(cfg, target: np.ndarray, intr: IntrinsicsConfig, rng: np.random.Generator) -> Camera:
    """The true cameras of a trajectory config (``trajectory_config``'s output), float64."""
    return TRAJECTORIES[cfg.kind][1](cfg, np.asarray(target, dtype=np.float64), intr, rng)
