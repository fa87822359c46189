"""Contact sheets of simulated VIDEO_DIRs: a few frames of each, one row per directory.

    python -m pipeline.sim.sheet docs/sim_presets.png outputs/sim/pmo outputs/sim/handheld ...

Colour frames come from images/ (or the video); a scene without colour shows its depth
(near = warm), its mask outlined.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..formats import read_depth, read_json


def _video_frames(path: Path, picks: list[int]) -> list[np.ndarray]:
    import cv2

    cap = cv2.VideoCapture(str(path))
    frames, k = [], 0
    while True:
        ok, img = cap.read()
        if not ok:
            break
        if k in picks:
            frames.append(img)
        k += 1
    cap.release()
    return frames


def _depth_view(path: Path, mask_path: Path) -> np.ndarray:
    import cv2

    depth = read_depth(path)
    valid = depth > 0
    view = np.zeros((*depth.shape, 3), dtype=np.uint8)
    if valid.any():
        lo, hi = np.percentile(depth[valid], [1, 99])
        scaled = np.clip((hi - depth) / max(hi - lo, 1e-6), 0, 1)
        colours = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
        # Sparse points are single pixels: grow them so they show at sheet scale.
        grown = cv2.dilate(np.where(valid[..., None], colours, 0).astype(np.uint8), np.ones((3, 3), np.uint8))
        view = grown
    if mask_path.is_file():
        mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
        contours, _ = cv2.findContours((mask > 0).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(view, contours, -1, (255, 255, 255), 1)
    return view


def row(d: Path, count: int, height: int) -> tuple[str, np.ndarray]:
    """A label and ``count`` evenly spaced frames of one VIDEO_DIR, scaled to ``height``."""
    import cv2

    meta = read_json(d / "meta.json")
    n = meta["frames"]
    # i * n / count, not the last frame: an orbit's rings then show four different azimuths.
    picks = sorted({i * n // count for i in range(count)})
    video = d / meta["outputs"]["video"] if "video" in meta["outputs"] else None
    if video is not None:
        tiles = _video_frames(video, picks)
    elif "images" in meta["outputs"]:
        files = sorted((d / "images").iterdir())
        tiles = [cv2.imread(str(files[i])) for i in picks]
    else:
        tiles = [_depth_view(d / "depth" / f"{i:06d}.{meta['depth']['format']}", d / "masks" / f"{i:06d}.png")
                 for i in picks]
    tiles = [cv2.resize(t, (round(t.shape[1] * height / t.shape[0]), height), interpolation=cv2.INTER_AREA)
             for t in tiles]
    label = f"{meta['scene']}: {n} frames, effects {', '.join(meta['effects'])}"
    return label, np.concatenate(tiles, axis=1)


def contact_sheet(dirs: list[Path], out: Path, count: int = 4, height: int = 180) -> Path:
    import cv2

    rows = [row(Path(d), count, height) for d in dirs]
    width = max(strip.shape[1] for _, strip in rows)
    parts = []
    for label, strip in rows:
        band = np.full((24, width, 3), 255, dtype=np.uint8)
        cv2.putText(band, label, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        parts += [band, np.pad(strip, ((0, 4), (0, width - strip.shape[1]), (0, 0)), constant_values=255)]
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), np.concatenate(parts, axis=0))
    return Path(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="the PNG to write")
    ap.add_argument("dirs", type=Path, nargs="+", help="VIDEO_DIRs written by dist-sim")
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--height", type=int, default=180)
    args = ap.parse_args()
    contact_sheet(args.dirs, args.out, args.frames, args.height)


if __name__ == "__main__":
    main()
