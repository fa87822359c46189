"""Files of a VIDEO_DIR: frames, masks, depth, cameras.json, gt/ and meta.json.

The cameras.json schema is in the ``pipeline.sim`` docstring; ``read_cameras`` is its
reference reader.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from dist_core import Camera, export_mesh

# Everything the simulator may write: cleared before a run so that no file from an earlier
# run with other effects survives (a depth-only scene must leave no images/).
OUTPUTS = ("images", "masks", "depth", "cameras.json", "meta.json", "gt", "video.mp4")


def clear_outputs(out: Path) -> None:
    for name in OUTPUTS:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def to_uint8(image: np.ndarray) -> np.ndarray:  # [H, W, 3] float in [0, 1] -> uint8
    return np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)


def write_image(path: Path, image: np.ndarray) -> None:
    import cv2

    params = [cv2.IMWRITE_JPEG_QUALITY, 92] if path.suffix == ".jpg" else []
    cv2.imwrite(str(path), cv2.cvtColor(to_uint8(image), cv2.COLOR_RGB2BGR), params)


def write_mask(path: Path, mask: np.ndarray) -> None:
    import cv2

    cv2.imwrite(str(path), mask.astype(np.uint8) * 255)


def write_depth(path: Path, depth: np.ndarray) -> None:
    """``.png``: uint16 millimetres (0 = missing, beyond 65.535 m clipped); ``.npy``: metres."""
    if path.suffix == ".npy":
        np.save(path, depth.astype(np.float32))
        return
    import cv2

    mm = np.clip(np.rint(depth.astype(np.float64) * 1000.0), 0, 65535).astype(np.uint16)
    cv2.imwrite(str(path), mm)


def read_depth(path: Path) -> np.ndarray:
    """Depth in metres [H, W] float32, 0 = missing, from either format."""
    if Path(path).suffix == ".npy":
        return np.load(path).astype(np.float32)
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32) / 1000.0


def cameras_json(cams: Camera, names: Optional[list[str]]) -> dict:
    """The schema's dict; ``names=None`` writes intrinsics only (poses unknown)."""
    H, W = cams.size
    K = cams.K.double()
    shared = bool(torch.all(K == K[0]))
    doc = {"width": W, "height": H, "K": K[0].tolist()}
    if names is not None:
        doc["frames"] = [
            {"name": n, "R": cams.R[i].double().tolist(), "t": cams.t[i].double().tolist(),
             **({} if shared else {"K": K[i].tolist()})}
            for i, n in enumerate(names)
        ]
    return doc


def read_cameras(path: Path) -> tuple[Optional[Camera], list[str], list[float]]:
    """cameras.json -> (Camera in float64 or None without poses, frame names, shared K)."""
    doc = json.loads(Path(path).read_text())
    size = (int(doc["height"]), int(doc["width"]))
    frames = doc.get("frames")
    if not frames:
        return None, [], doc["K"]
    K = torch.tensor([f.get("K", doc["K"]) for f in frames], dtype=torch.float64)
    R = torch.tensor([f["R"] for f in frames], dtype=torch.float64)
    t = torch.tensor([f["t"] for f in frames], dtype=torch.float64)
    return Camera(K, R, t, size), [f["name"] for f in frames], doc["K"]


def write_json(path: Path, doc: dict) -> None:
    path.write_text(json.dumps(doc, indent=1) + "\n")


def write_gt(out: Path, mesh, cams: Camera, names: list[str]) -> None:
    gt = out / "gt"
    gt.mkdir(parents=True, exist_ok=True)
    export_mesh(gt / "mesh_canonical.ply", mesh.canonical, mesh.faces)
    write_json(gt / "sim3.json", {"scale": mesh.scale, "R": mesh.R.tolist(), "t": mesh.t.tolist()})
    write_json(gt / "cameras.json", cameras_json(cams, names))


def write_frames(seq, image_format: str) -> dict[str, int]:
    """Every output an effect made, per frame; returns the count written per directory."""
    counts = {}
    frames = seq.frames

    def each(dirname: str, suffix: str, get, write):
        if get(frames[0]) is None:
            return
        d = seq.out / dirname
        d.mkdir(parents=True, exist_ok=True)
        for f in frames:
            write(d / f"{f.name}{suffix}", get(f))
        counts[dirname] = len(frames)

    if seq.video is None:
        each("images", f".{image_format}", lambda f: f.image, write_image)
    each("masks", ".png", lambda f: f.mask, write_mask)
    each("depth", f".{seq.depth_format}", lambda f: f.depth, write_depth)
    return counts
