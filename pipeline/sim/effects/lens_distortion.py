"""``lens_distortion``: a lens with OpenCV's radial-tangential distortion, the same for all frames.

Every view is cast again through the distorted pixel grid: the ray of pixel ``p`` is the one
whose pinhole projection, distorted with ``k1, k2, p1, p2``, lands on ``p`` (the inverse
found iteratively, to 1e-12). So every later effect (colour, shading, background, masks,
depth) sees the distorted camera; it must come first. ``gt/cameras.json`` states the
coefficients; the input's ``cameras.json`` (scene.cameras = given or intrinsics) states them
only with ``stated: true``; otherwise the pipeline has to estimate them (COLMAP's
``poses.camera_model``). Not modelled: motion blur's flow still uses the pinhole projection.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ... import lens
from ..errors import SimConfigError
from .registry import register


@dataclass
class LensDistortionConfig:
    k1: float = -0.1  # barrel, about a phone's main camera before its own correction
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    stated: bool = False  # the input cameras.json states the coefficients


@register("lens_distortion", LensDistortionConfig, first=True)
def apply(seq, cfg: LensDistortionConfig, rng) -> None:
    from ..state import Frame

    d = lens.coefficients({"k1": cfg.k1, "k2": cfg.k2, "p1": cfg.p1, "p2": cfg.p2})
    if d is None:
        seq.notes["lens_distortion"] = {"skipped": "all coefficients are zero"}
        return
    H, W = seq.size
    v, u = np.mgrid[0:H, 0:W] + 0.5
    uv = np.stack([u.ravel(), v.ravel()], -1)
    worst = 0.0
    for i, frame in enumerate(seq.frames):
        cam = seq.cameras[i]
        K = cam.K[0].double().numpy()
        xy = lens.undistort_pixels(uv, K, d)
        # How well the inverse holds: distorting it again must give the pixel back.
        back = lens.distort_points(xy, d) * K[:2] + K[2:]
        worst = max(worst, float(np.abs(back - uv).max()))
        if worst > 1e-3:
            raise SimConfigError(f"scene.params.lens_distortion: the distortion cannot be inverted over the image "
                                 f"(error {worst:.2g} px): coefficients too strong")
        seq.frames[i] = Frame(frame.name, seq.caster.cast(cam, np.concatenate([xy, np.ones((len(xy), 1))], 1)))
    seq.distortion = d
    seq.distortion_stated = bool(cfg.stated)
    seq.notes["lens_distortion"] = {"coefficients": [float(x) for x in d], "inverse_error_px": worst}
