"""Stage ``observe``: masks and depth, checked against the frames and normalised.

Masks: PNG, nonzero = object (``observe.masks=none`` leaves them out: DIST on depth alone).
Without masks/ (``observe.masks=auto``, the default) or with ``observe.masks=estimate`` they
are estimated from the posed colour frames (``pipeline/segment.py``) and written to
``observe/masks_estimated/`` with a contact sheet ``observe/masks_estimated.png``; the pixels
whose label is unsure (``segment.contact_gap``) go to ``observe/unsure.npy``.
Depth: 16-bit PNG in millimetres (0 = missing) or ``.npy`` in metres (0 or NaN = missing).
Both are matched to frames by file stem, must cover every frame and have the frames' source size, and are resampled (nearest) to the ingested size. Optional
Where poses found lens distortion, both are undistorted (as the frames were) before the
optional sparsification for experiments (``cfg.observe.depth_keep``: ``dense``, ``"10%"`` or a point
count per frame, as in DIST's sparse-depth table).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from omegaconf import OmegaConf

from .. import lens, segment
from ..errors import InputError
from ..formats import (CAMERAS, read_cameras, read_depth, read_frame, read_frame_index, read_mask, read_observations,
                       write_mask, write_observations)
from .contract import StageResult, cached, done_summary, input_text, settings_hash

NAME = "observe"
KEY_FIGURE = "mask_fraction"


def _files(folder: Path, suffixes) -> dict[str, Path]:
    return {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in suffixes} if folder.is_dir() else {}


def _match(files: dict[str, Path], frames: list[dict], folder: Path) -> list[Path]:
    """The file of every frame, by stem (videos: the frame index, zero-padded or not)."""
    out = []
    for f in frames:
        p = files.get(f["name"]) or files.get(str(f["index"]))
        if p is None:
            raise InputError(folder, f"{len(files)} files for {len(frames)} frames: none for frame {f['name']!r}")
        out.append(p)
    return out


def _resized(a: np.ndarray, path: Path, what: str, size_src, size, fix=None) -> np.ndarray:
    """``a`` [H, W] at the frames' source or ingested size -> the ingested size (nearest),
    undistorted first by ``fix(a, what)`` (``lens.undistorter``) at the size it comes in."""
    if (a.shape[1], a.shape[0]) not in (tuple(size_src), tuple(size)):
        raise InputError(path, f"{what} is {a.shape[1]}x{a.shape[0]}, frames are {size_src[0]}x{size_src[1]}")
    if fix is not None:
        a = fix(a, what)
    return cv2.resize(a, tuple(size), interpolation=cv2.INTER_NEAREST)


def _mask(path: Path, size_src, size, fix=None) -> np.ndarray:
    """The mask of one frame at the ingested size; one all object or all background says
    nothing about the shape (a mask saved inverted or blank) and is refused."""
    m = _resized(read_mask(path).astype(np.uint8), path, "mask", size_src, size, fix).astype(np.uint8) > 0
    if m.all() or not m.any():
        raise InputError(path, f"mask is {'all object' if m.all() else 'empty'} (nonzero = object, 0 = background)")
    return m


def sparsify(depth: np.ndarray, keep, seed: int) -> np.ndarray:
    """Keep a fraction ("10%") or a number of the valid pixels of each frame [N, H, W]."""
    if keep in (None, "dense"):
        return depth
    rng = np.random.default_rng(seed)
    out = np.zeros_like(depth)
    for i, d in enumerate(depth):
        idx = np.flatnonzero(d > 0)
        n = round(len(idx) * float(str(keep).rstrip("%")) / 100) if str(keep).endswith("%") else min(int(keep), len(idx))
        sel = rng.choice(idx, size=n, replace=False)
        out[i].flat[sel] = d.flat[sel]
    return out


def mask_source(cfg, has_files: bool, colour: bool, views: int) -> str | None:
    """Where this run's masks come from: "given" (masks/), "estimate" or None."""
    mode = cfg.observe.masks
    if mode == "none":
        return None
    if mode == "given" or (mode == "auto" and has_files):
        return "given" if has_files else None
    if not colour or views < 2:
        if mode == "estimate":
            raise InputError(Path(cfg.input), "observe.masks=estimate needs colour frames and at least 2 posed views")
        return None
    return "estimate"


def _estimate(cfg, workdir: Path, cams, progress) -> tuple[np.ndarray, dict]:
    """Masks from the posed frames (and COLMAP's points where SfM ran), their files and sheet."""
    from .align import up_direction
    from .views import overlay

    frames = np.stack([read_frame(workdir, n) for n in cams.names])
    pts_file = workdir / "points3D.npy"
    pts = np.load(pts_file) if pts_file.exists() else None
    seg = segment.SegmentConfig(**{k: getattr(cfg.observe.segment, k) for k in segment.SegmentConfig.__dataclass_fields__})
    bar = (lambda i, n: progress(i, n, "estimating masks")) if progress else None  # noqa: E731
    masks, unsure, info = segment.estimate_masks(frames, cams.Ks, cams.R, cams.t, pts, up_direction(cams.camera()),
                                                 seg, bar)
    out = workdir / "observe" / "masks_estimated"
    out.mkdir(parents=True, exist_ok=True)
    for n, m in zip(cams.names, masks):
        write_mask(out / f"{n}.png", m)
    picks = np.linspace(0, len(masks) - 1, min(6, len(masks))).round().astype(int)
    sheet = []
    for i in picks:  # the mask green, the unsure pixels (the fit leaves them to the prior) yellow
        img = overlay(frames[i], masks[i], None)
        img[unsure[i]] = (0.45 * img[unsure[i]] + 0.55 * np.array([0, 210, 255])).astype(np.uint8)
        sheet.append(img)
    cv2.imwrite(str(workdir / "observe" / "masks_estimated.png"), np.concatenate(sheet, 1))
    return masks, unsure, {"masks_source": "estimated", "ground_plane": info["ground_plane"] is not None,
                           "object_radius": round(info["radius"] / info["camera_distance"], 3),
                           "unsure_fraction": round(info["unsure_fraction"], 4),
                           "hull_agreement": round(info["hull_agreement"], 4)}


def _observe(cfg, frames: list[dict], mfiles, dfiles, size_src, size, workdir: Path, cams, source,
             progress=None) -> dict:
    src = Path(cfg.input)
    colour_only = cfg.method == "lin" or (cfg.optim.w_photo or 0) > 0  # frames compared with each other
    if not (mfiles or dfiles or colour_only or source == "estimate"):
        raise InputError(src, "no masks/ and no depth/: nothing to fit the shape to (observation=photometric "
                              "fits the colours alone)")
    summary = {"masks": bool(mfiles) or source == "estimate", "depth": bool(dfiles)}
    # Undistorted at the size they come in (the source's, mostly), then downsized.
    fix = None if cams.distortion is None else lens.undistorter(cams.K, cams.distortion, size)
    masks = depth = unsure = None
    if mfiles:
        masks = np.stack([_mask(p, size_src, size, fix) for p in _match(mfiles, frames, src / "masks")])
    elif source == "estimate":  # the frames are undistorted already
        masks, unsure, more = _estimate(cfg, workdir, cams, progress)
        summary.update(more)
    if masks is not None:
        summary["mask_fraction"] = round(float(masks.mean()), 4)
    if dfiles:
        depth = np.stack([_resized(read_depth(p), p, "depth", size_src, size, fix)
                          for p in _match(dfiles, frames, src / "depth")])
        depth = sparsify(depth, cfg.observe.depth_keep, cfg.seed)
        summary["depth_pixels"] = int((depth > 0).sum())
    write_observations(workdir, masks, depth, unsure)
    return summary


def run(cfg, workdir: Path, progress=None) -> StageResult:
    """Reads ``frames.json``, ``cameras.json`` (the posed frames, in order) and the input's
    ``masks/`` and ``depth/``; writes ``observe/masks.npy`` [N, H, W] bool and
    ``observe/depth.npy`` [N, H, W] float32 metres at the ingested size."""
    workdir = Path(workdir)
    src = Path(cfg.input)
    index = read_frame_index(workdir)
    cams = read_cameras(workdir / CAMERAS)
    names = cams.names
    by_name = {f["name"]: f for f in index.frames}
    frames = [by_name[n] for n in names]
    mfiles = _files(src / "masks", (".png", ".jpg"))
    source = mask_source(cfg, bool(mfiles), index.colour, len(names))
    mfiles = mfiles if source == "given" else {}
    dfiles = _files(src / "depth", (".png", ".npy"))
    dist = None if cams.distortion is None else cams.distortion.tolist()
    seen = input_text(workdir, CAMERAS, "poses") if source == "estimate" else None  # the estimate's input
    # The estimator's settings only where it runs: tuning it leaves given masks' runs cached.
    settings = {k: v for k, v in OmegaConf.to_container(OmegaConf.structured(cfg.observe), resolve=True).items()
                if source == "estimate" or k != "segment"}
    key = settings_hash(settings, source, seen, names, index.size, dist, {k: p.stat().st_mtime_ns for k, p in {**mfiles, **dfiles}.items()})
    outputs = ((["observe/masks.npy"] if source else []) + (["observe/unsure.npy"] if source == "estimate" else [])
               + (["observe/depth.npy"] if dfiles else []))
    return cached(workdir, NAME, key, outputs,
                  lambda: _observe(cfg, frames, mfiles, dfiles, index.source_size, index.size, workdir, cams, source,
                                   progress))


def observations(workdir: Path) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(masks [N, H, W] bool, depth [N, H, W] metres), each None where the input had none;
    an InputError where observe wrote one that is gone since."""
    summary = done_summary(workdir, NAME)
    if summary is None:
        raise InputError(Path(workdir), "stage observe has not finished here (drop only=, or run only=observe first)")
    masks, depth = read_observations(workdir)
    for what, got in (("masks", masks), ("depth", depth)):
        if summary.get(what) and got is None:
            raise InputError(Path(workdir) / "observe" / f"{what}.npy", "missing (rerun with force=[observe])")
    return masks, depth
