"""Stage ``observe``: masks and depth, checked against the frames and normalised.

Masks: PNG, nonzero = object. Depth: 16-bit PNG in millimetres (0 = missing) or ``.npy`` in
metres (0 or NaN = missing). Both are matched to frames by file stem, must cover every frame
and have the frames' source size, and are resampled (nearest) to the ingested size. Optional
sparsification for experiments (``cfg.observe.depth_keep``: ``dense``, ``"10%"`` or a point
count per frame, as in DIST's sparse-depth table). Writes ``observe/masks.npy`` [N, H, W] bool
and ``observe/depth.npy`` [N, H, W] float32 metres, frames in ``cameras.json`` order.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .poses import load_cameras
from .stage import InputError, is_done, mark_done, read_json, settings_hash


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


def read_mask(path: Path, size_src, size) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise InputError(path, "unreadable mask image")
    if m.ndim == 3:
        m = m.max(-1)
    if (m.shape[1], m.shape[0]) not in (tuple(size_src), tuple(size)):
        raise InputError(path, f"mask is {m.shape[1]}x{m.shape[0]}, frames are {size_src[0]}x{size_src[1]}")
    m = (m > 0).astype(np.uint8)
    return cv2.resize(m, tuple(size), interpolation=cv2.INTER_NEAREST) > 0


def read_depth(path: Path, size_src, size) -> np.ndarray:
    if path.suffix == ".npy":
        try:
            d = np.load(path)
        except ValueError:
            raise InputError(path, "not a readable .npy array") from None
        if not np.issubdtype(d.dtype, np.floating):
            raise InputError(path, f"depth .npy must be float metres, got {d.dtype}")
        d = d.astype(np.float32)
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise InputError(path, "unreadable depth image")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise InputError(path, f"depth PNG must be single-channel 16-bit millimetres, got {raw.dtype} "
                                   f"with {1 if raw.ndim == 2 else raw.shape[2]} channels")
        d = raw.astype(np.float32) / 1000.0
    if d.ndim != 2 or (d.shape[1], d.shape[0]) not in (tuple(size_src), tuple(size)):
        raise InputError(path, f"depth is {'x'.join(map(str, d.shape[::-1]))}, frames are {size_src[0]}x{size_src[1]}")
    if np.isnan(d).all():
        raise InputError(path, "depth is NaN everywhere")
    if (np.nan_to_num(d) < 0).any():
        raise InputError(path, f"negative depth (min {np.nanmin(d):.3f})")
    d = np.nan_to_num(d, nan=0.0)
    return cv2.resize(d, tuple(size), interpolation=cv2.INTER_NEAREST)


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


def run(cfg, workdir: Path) -> dict:
    workdir = Path(workdir)
    src = Path(cfg.input)
    frames_doc = read_json(workdir / "frames.json")
    _, names = load_cameras(workdir)
    by_name = {f["name"]: f for f in frames_doc["frames"]}
    frames = [by_name[n] for n in names]
    mfiles = _files(src / "masks", (".png", ".jpg"))
    dfiles = _files(src / "depth", (".png", ".npy"))
    key = settings_hash(cfg.observe, names, {k: p.stat().st_mtime_ns for k, p in {**mfiles, **dfiles}.items()})
    out = workdir / "observe"
    if done := is_done(workdir, "observe", key):
        return done
    size_src, size = frames_doc["source_size"], (frames_doc["width"], frames_doc["height"])
    out.mkdir(parents=True, exist_ok=True)
    summary = {"masks": bool(mfiles), "depth": bool(dfiles)}
    if mfiles:
        masks = np.stack([read_mask(p, size_src, size) for p in _match(mfiles, frames, src / "masks")])
        np.save(out / "masks.npy", masks)
        summary["mask_fraction"] = round(float(masks.mean()), 4)
    if dfiles:
        depth = np.stack([read_depth(p, size_src, size) for p in _match(dfiles, frames, src / "depth")])
        depth = sparsify(depth, cfg.observe.depth_keep, cfg.seed)
        np.save(out / "depth.npy", depth)
        summary["depth_pixels"] = int((depth > 0).sum())
    if not (mfiles or dfiles):
        raise InputError(src, "no masks/ and no depth/: nothing to fit the shape to (the photometric "
                              "warp alone is not implemented yet)")
    return mark_done(workdir, "observe", key, summary)


def masks_at(masks: np.ndarray, size: tuple[int, int]):
    """Masks [N, H, W] -> bool tensor [N, *size]: a pixel is object where most of its area is."""
    import torch

    m = torch.tensor(masks, dtype=torch.float32)[:, None]
    return torch.nn.functional.interpolate(m, size=tuple(size), mode="area")[:, 0] > 0.5


def load(workdir: Path) -> tuple[np.ndarray | None, np.ndarray | None]:
    out = Path(workdir) / "observe"
    m, d = out / "masks.npy", out / "depth.npy"
    return (np.load(m) if m.exists() else None), (np.load(d) if d.exists() else None)
