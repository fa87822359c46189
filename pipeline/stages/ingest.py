"""Stage ``ingest``: frames from a video file (OpenCV) or ``images/`` -> ``frames/`` + ``frames.json``.

Options (``cfg.ingest``): ``stride`` (keep the sharpest frame of every k), ``max_frames`` (then thin evenly
to at most this many), ``max_side`` (resize so the longer side is at most this, keeping the
aspect), ``blur_reject`` with ``blur_ratio`` (drop frames whose variance of the Laplacian is
below ``blur_ratio`` times the median: motion-blurred frames hurt matching and silhouettes).
Frames are read twice, one at a time (to score, then to write), so a long video never sits in
memory.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..console import native_output_to
from ..errors import InputError
from ..formats import (FrameIndex, image_files, read_depth, read_frame_index, read_image, read_mask, scaled,
                       write_frames)
from .contract import StageResult, cached, settings_hash

NAME = "ingest"
KEY_FIGURE = "frames"
VIDEO_EXT = (".mp4", ".mov", ".avi", ".mkv")
MIN_SIDE = 16  # pixels: smaller frames have nothing to match or fit


def find_source(video_dir: Path) -> tuple[str, list[Path]]:
    """("video", [file]) or ("images", sorted frame files); InputError when there is neither."""
    video_dir = Path(video_dir)
    if not video_dir.is_dir():
        raise InputError(video_dir, "no such directory")
    img_dir = video_dir / "images"
    if img_dir.is_dir():
        files = image_files(img_dir)
        if not files:
            raise InputError(img_dir, "no .png or .jpg frames")
        stems = {}
        for f in files:
            if f.stem in stems:  # masks, depth and poses name frames by stem: one would be lost
                raise InputError(img_dir, f"two frames named {f.stem!r}: {stems[f.stem].name} and {f.name}")
            stems[f.stem] = f
        return "images", files
    videos = sorted(p for p in video_dir.iterdir() if p.suffix.lower() in VIDEO_EXT)
    if videos:
        return "video", videos[:1]
    for sub, ext in (("depth", (".png", ".npy")), ("masks", (".png", ".jpg", ".jpeg"))):
        files = sorted(p for p in (video_dir / sub).glob("*") if p.suffix.lower() in ext)
        if files:  # no colour (DIST's sparse-depth setting): the frames are these views
            return "observations", files
    raise InputError(video_dir, "no video file (*.mp4|*.mov|*.avi), no images/ folder and no masks/ or depth/")


def _read_video(path: Path, log: Path):
    with native_output_to(log):
        cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(path, "cannot be opened as a video (corrupt or unsupported codec)")
    i = 0
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        yield f"{i:06d}", f"{path.name}:{i}", frame
        i += 1
    cap.release()
    if i == 0:
        raise InputError(path, "no decodable frames (corrupt video?)")


def sharpness(img: np.ndarray) -> float:
    """Variance of the Laplacian of the grey image: low for blurred frames."""
    return float(cv2.Laplacian(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cv2.CV_64F).var())


def _resize(W: int, H: int, max_side: int) -> tuple[float, tuple[int, int]]:
    """The scale that brings the longer side to at most ``max_side`` (0: none; never up) and
    the size (W, H) it gives."""
    scale = min(1.0, max_side / max(H, W)) if max_side else 1.0
    return scale, scaled((W, H), scale)


def _views_without_colour(cfg, workdir: Path, files: list[Path]) -> dict:
    """Frames named after the depth (or mask) files, at their size; no images are written."""
    shapes = {p: (read_depth(p) if p.parent.name == "depth" else read_mask(p)).shape for p in files}
    H, W = shapes[files[0]]
    odd = next((p for p in files if shapes[p] != (H, W)), None)
    if odd is not None:
        raise InputError(odd, f"is {shapes[odd][1]}x{shapes[odd][0]}, {files[0].name} is {W}x{H}")
    scale, size = _resize(W, H, cfg.ingest.max_side)
    records = [{"name": p.stem, "source": f"{p.parent.name}/{p.name}", "index": i, "sharpness": None}
               for i, p in enumerate(files)]
    write_frames(workdir, FrameIndex(size[0], size[1], [W, H], scale, "none", records, [], [p.stem for p in files]), ())
    return {"frames": len(records), "rejected_blurry": 0, "size": [size[0], size[1]], "colour": False}


def _frames(kind: str, files: list[Path], log: Path, only: set[int] | None = None):
    """(index, name, source, image) of the input's frames, one at a time (a long video never
    sits in memory); ``only``: just these indices (a video is still decoded in order)."""
    if kind == "video":
        for i, (name, source, img) in enumerate(_read_video(files[0], log)):
            if only is None or i in only:
                yield i, name, source, img
        return
    for i, p in enumerate(files):
        if only is None or i in only:
            yield i, p.stem, p.name, read_image(p)


def _ingest(cfg, workdir: Path, kind: str, files: list[Path]) -> dict:
    if kind == "observations":
        return _views_without_colour(cfg, workdir, files)
    c = cfg.ingest
    where = lambda source: Path(cfg.input) / "images" / source if kind == "images" else files[0]  # noqa: E731
    stride = max(1, int(c.stride))
    names, sources, best = [], [], {}  # best: stride window -> (sharpness, frame index)
    first = None
    # Pass 1: sizes and sharpness only; in each stride window the sharpest frame is the candidate.
    for i, name, source, img in _frames(kind, files, workdir / "ingest.log"):
        if first is None:
            first = img.shape[:2]
        elif img.shape[:2] != first:
            raise InputError(where(source), f"frames of mixed sizes: {img.shape[1]}x{img.shape[0]} vs "
                                            f"{first[1]}x{first[0]}")
        names.append(name)
        sources.append(source)
        sh = sharpness(img)
        w = i // stride
        if w not in best or sh > best[w][0]:
            best[w] = (sh, i)
    sharp = {i: sh for sh, i in best.values()}
    keep = sorted(sharp)
    rejected = []
    if c.blur_reject and len(keep) > 2:
        med = float(np.median(list(sharp.values())))
        rejected = [i for i in keep if sharp[i] < c.blur_ratio * med]
        keep = [i for i in keep if i not in rejected]
    if c.max_frames and len(keep) > c.max_frames:
        keep = [keep[round(j)] for j in np.linspace(0, len(keep) - 1, int(c.max_frames))]
    if not keep:
        raise InputError(cfg.input, "no frames left after stride and blur rejection")
    H, W = first
    scale, size = _resize(W, H, c.max_side)
    if min(size) < MIN_SIDE:
        raise InputError(where(sources[0]), f"frames of {W}x{H} are {size[0]}x{size[1]} after resizing "
                                            f"(ingest.max_side={c.max_side}); both sides must be at least "
                                            f"{MIN_SIDE} pixels")
    records = [{"name": names[i], "source": sources[i], "index": i, "sharpness": round(sharp[i], 2)} for i in keep]
    # COLMAP's features want more pixels than the fit: its own copy where that is larger.
    sfm_scale, sfm_size = _resize(W, H, c.sfm_max_side)
    if sfm_size[0] <= size[0]:
        sfm_scale = None

    def resized(img, s, to):
        return cv2.resize(img, to, interpolation=cv2.INTER_AREA) if s != 1.0 else img

    # Pass 2: decode again and write the kept frames as they come.
    images = ((name, resized(img, scale, size), None if sfm_scale is None else resized(img, sfm_scale, sfm_size))
              for _, name, _, img in _frames(kind, files, workdir / "ingest.log", set(keep)))
    write_frames(workdir, FrameIndex(size[0], size[1], [W, H], scale, kind, records, [names[i] for i in rejected],
                                     names, sfm_scale), images)
    return {"frames": len(records), "rejected_blurry": len(rejected), "size": [size[0], size[1]]}


def frames_intact(workdir: Path) -> bool:
    """Every frame frames.json names is on disk (a deleted one means ingest runs again)."""
    try:
        index = read_frame_index(workdir)
    except InputError:
        return False
    dirs = {"frames", index.sfm_dir}
    return not index.colour or all((workdir / d / f"{n}.png").exists() for d in dirs for n in index.names)


def run(cfg, workdir: Path, progress=None) -> StageResult:
    """Reads the input's video or ``images/`` (without either: the names and size of its
    ``depth/`` or ``masks/`` files); writes ``frames/<name>.png`` and ``frames.json`` (the kept
    frames, their size, the resize scale, the blurry frames rejected)."""
    workdir = Path(workdir)
    kind, files = find_source(Path(cfg.input))
    key = settings_hash(cfg.ingest, [str(f) for f in files], [f.stat().st_mtime_ns for f in files])
    return cached(workdir, NAME, key, ["frames.json"], lambda: _ingest(cfg, workdir, kind, files),
                  intact=lambda: frames_intact(workdir))
