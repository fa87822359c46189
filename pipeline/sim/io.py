"""What the simulator writes into a VIDEO_DIR: frames, masks, depth, cameras.json and gt/.

The file formats themselves belong to ``pipeline.formats`` (the same code reads them back in
``dist-recon``); this module decides which files a scene gets.
"""
from __future__ import annotations

import shutil
from pathlib import Path

from dist_core import Camera, export_mesh

from ..formats import CAMERAS, Similarity, write_cameras, write_depth, write_image, write_mask, write_similarity

# Everything the simulator may write: cleared before a run so that no file from an earlier
# run with other effects survives (a depth-only scene must leave no images/).
OUTPUTS = ("images", "masks", "depth", CAMERAS, "meta.json", "gt", "video.mp4")


def clear_outputs(out: Path) -> None:
    for name in OUTPUTS:
        p = out / name
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def write_gt(out: Path, mesh, cams: Camera, names: list[str], distortion=None) -> None:
    gt = out / "gt"
    gt.mkdir(parents=True, exist_ok=True)
    export_mesh(gt / "mesh_canonical.ply", mesh.canonical, mesh.faces)
    write_similarity(gt / "sim3.json", Similarity(mesh.scale, mesh.R, mesh.t))
    write_cameras(gt / CAMERAS, cams, names, distortion=distortion)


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
