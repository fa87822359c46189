"""``motion_blur``: the image integrated while the camera moves during the exposure.

Each pixel's visible point (object, background plane, or a direction at infinity) is
reprojected into the neighbouring frames' cameras; the image is averaged along that flow
over the open-shutter interval centred on the frame's time. Approximations: motion is
linear between frames, the flow is taken at the output pixel, and occlusions that change
during the exposure are ignored. Needs ``image``; changes only it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .registry import register


@dataclass
class MotionBlurConfig:
    shutter: float = 0.5  # open fraction of the interval between frames
    max_samples: int = 24


def _flow(seq, frame, j: int) -> np.ndarray:
    """Image motion [H, W, 2] of each pixel's visible point from this frame to frame j."""
    h = frame.hits
    cam = seq.cameras[j]
    R, t, K = (x[0].double().numpy() for x in (cam.R, cam.t, cam.K))
    finite = np.isfinite(frame.visible_t)
    dist = np.where(finite, frame.visible_t, 0.0)[..., None]
    # Points at infinity move with the rotation only: project their direction.
    xc = np.where(finite[..., None], (h.origin + dist * h.dirs) @ R.T + t, h.dirs @ R.T)
    z = np.where(np.abs(xc[..., 2:3]) < 1e-9, 1e-9, xc[..., 2:3])
    uv = np.concatenate([K[0] * xc[..., 0:1] / z + K[2], K[1] * xc[..., 1:2] / z + K[3]], axis=-1)
    H, W = seq.size
    v, u = np.mgrid[0:H, 0:W] + 0.5
    return uv - np.stack([u, v], -1)


@register("motion_blur", MotionBlurConfig, needs={"image"})
def apply(seq, cfg: MotionBlurConfig, rng) -> None:
    n = len(seq.frames)
    if n < 2:
        seq.notes["motion_blur"] = {"skipped": "a single frame does not move"}
        return
    import cv2

    H, W = seq.size
    v, u = np.mgrid[0:H, 0:W].astype(np.float32)  # OpenCV's pixel centres are integers
    blurred = []
    for i, frame in enumerate(seq.frames):
        # Forward half towards i+1, backward half towards i-1 (mirrored at the ends).
        fwd = _flow(seq, frame, i + 1) if i + 1 < n else -_flow(seq, frame, i - 1)
        bwd = _flow(seq, frame, i - 1) if i > 0 else -fwd
        longest = max(np.abs(fwd).max(), np.abs(bwd).max()) * cfg.shutter / 2
        k = int(np.clip(np.ceil(longest) + 1, 2, cfg.max_samples))
        acc = np.zeros((H, W, 3), dtype=np.float32)
        for s in np.linspace(-cfg.shutter / 2, cfg.shutter / 2, k):
            # At time s the pixel sees the point that, at the frame's time, was at x - s*flow.
            flow = ((fwd if s >= 0 else bwd) * abs(s)).astype(np.float32)
            acc += cv2.remap(frame.image, u - flow[..., 0], v - flow[..., 1], cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REPLICATE)
        blurred.append(acc / k)
    for frame, img in zip(seq.frames, blurred):
        frame.image = img
