"""``video``: the frames as video.mp4 through OpenCV instead of images/.

Frame k of the video is the frame named f"{k:06d}" in masks/, depth/ and cameras.json.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..errors import SimConfigError
from .registry import register


@dataclass
class VideoConfig:
    fps: float = 24.0
    fourcc: str = "mp4v"


@register("video", VideoConfig, needs={"image"}, makes={"video"})
def apply(seq, cfg: VideoConfig, rng) -> None:
    import cv2

    from ...formats import to_uint8

    H, W = seq.size
    path = seq.out / "video.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*cfg.fourcc), float(cfg.fps), (W, H))
    if not writer.isOpened():
        raise SimConfigError(f"video: OpenCV cannot write {path} with fourcc {cfg.fourcc!r}")
    try:
        for frame in seq.frames:
            writer.write(cv2.cvtColor(to_uint8(frame.image), cv2.COLOR_RGB2BGR))
    finally:
        writer.release()
    seq.video = path
