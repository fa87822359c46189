"""Stage ``export``: the fitted shape as coloured meshes, and overlays of its silhouette on the frames.

Marching cubes of the prior at the fitted code over the canonical cube [-1, 1]^3 (or the
fitted mesh itself, ``method=lin lin.variant=vertices``) -> ``mesh_canonical.ply``; the same mesh through the fitted similarity -> ``mesh.ply`` (world
frame of ``cameras.json``), both with vertex colours from the frames that see each vertex
(``export.colour_views`` of them); ``overlays/<frame>.png``: each frame with the mesh's silhouette
(green; the world mesh ray cast) and the observed mask's outline (red), seen by the refined
cameras where optimize refined them.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

import dist_core as dc

from ..config import torch_device
from ..formats import read_frame, read_frame_index, read_mesh, read_result, stage_cameras, write_mesh
from ..priors.load import decoder_mesh, load_prior
from .contract import StageResult, cached, done_key, input_text, settings_hash
from .lin import Raycaster
from .observe import observations
from .views import backdrop, overlay, spread

NAME = "export"
KEY_FIGURE = "faces"


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """``img`` [H, W, C] float32 sampled bilinearly at pixel positions ``uv`` [V, 2] (centres at
    +0.5, docs/conventions.md), the border replicated: [V, C].

    OpenCV's remap takes maps of fewer than 32767 rows and columns, and a mesh can have more
    vertices than that (the blobs of a failed fit, handheld table 10004 from estimated masks,
    stopped export here): the positions go to remap as rows of 1024."""
    n, cols = len(uv), 1024
    rows = max(1, -(-n // cols))
    maps = [np.pad(uv[:, k] - 0.5, (0, rows * cols - n)).astype(np.float32).reshape(rows, cols) for k in (0, 1)]
    out = cv2.remap(img, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(rows * cols, -1)[:n]


def vertex_colours(world: np.ndarray, caster: Raycaster, cams: dc.Camera, names: list[str], workdir: Path,
                   views: int) -> np.ndarray:
    """RGB uint8 [V, 3] of the world-frame mesh's vertices [V, 3] (``caster`` holds that
    mesh): the mean colour of the frames (``views`` of them, spread over the sequence) in
    which a vertex is visible, by a ray cast from the camera to the vertex that meets no other
    surface first; grey where none sees it."""
    H, W = cams.size
    total, seen = np.zeros((len(world), 3)), np.zeros(len(world))
    for i in spread(cams.B, views):
        cam = cams[[int(i)]]
        uv, z = cam.project(torch.tensor(world, dtype=cam.K.dtype)[None])
        uv, z = uv[0].double().numpy(), z[0].double().numpy()
        centre = cam.centers[0].double().numpy()
        ray = world - centre
        dist = np.linalg.norm(ray, axis=1)
        _, _, hit = caster.cast(np.broadcast_to(centre, ray.shape), ray / dist[:, None])
        # Float32 ray casting: a vertex's own surface is met within a few 1e-4 of its distance.
        visible = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H) \
            & (hit >= dist * (1 - 2e-3))
        img = read_frame(workdir, names[i], rgb=True).astype(np.float32)
        px = _bilinear(img, uv)
        total[visible] += px[visible]
        seen[visible] += 1
    out = np.full((len(world), 3), 128.0)
    out[seen > 0] = total[seen > 0] / seen[seen > 0, None]
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _export(cfg, workdir: Path) -> dict:
    fit = read_result(workdir)
    dev = torch_device(cfg)
    sim = fit.sim.sim3().to(dev)
    if fit.doc.get("mesh"):  # method=lin's free vertices: the fitted mesh itself
        verts, faces = read_mesh(workdir / fit.doc["mesh"])
    else:  # as the prior's own report meshes
        verts, faces = decoder_mesh(load_prior(cfg.prior_ref, dev), fit.code, cfg.export.resolution)
    with torch.no_grad():
        world = sim.apply(torch.tensor(verts, dtype=torch.float32, device=dev)).cpu().numpy()
    cams, names = stage_cameras(workdir, refined=True, dtype=torch.float32)
    caster = Raycaster(world, faces) if len(faces) else None
    colours = None
    if read_frame_index(workdir).colour and cfg.export.colour_views and caster:
        colours = vertex_colours(world, caster, cams, names, workdir, cfg.export.colour_views)
    write_mesh(workdir / "mesh_canonical.ply", verts, faces, colours)
    write_mesh(workdir / "mesh.ply", world, faces, colours)
    masks, _ = observations(workdir)
    sel = spread(cams.B, cfg.export.overlays)
    (workdir / "overlays").mkdir(exist_ok=True)
    # The overlays show the mesh the user gets, ray cast: the same silhouette as a sphere-traced
    # frame of the decoder up to the 128^3 grid's facets, in milliseconds instead of a second a
    # 320 px frame of the 6x192 decoder (5.6 of the demo's 8.8 export seconds).
    for i in sel:
        hit = (caster.pixels(cams[[int(i)]])[0] >= 0 if caster else np.zeros(cams.size, bool)).reshape(cams.size)
        cv2.imwrite(str(workdir / "overlays" / f"{names[i]}.png"),
                    overlay(backdrop(workdir, names[i]), hit, None if masks is None else masks[i]))
    return {"vertices": int(len(verts)), "faces": int(len(faces)), "overlays": int(len(sel)),
            "coloured": colours is not None}


def run(cfg, workdir: Path, progress=None) -> StageResult:
    """Reads ``optim/result.json``, the (refined) cameras, ``observe/masks.npy`` and
    ``frames/``; writes ``mesh_canonical.ply``, ``mesh.ply`` and ``overlays/``."""
    workdir = Path(workdir)
    # The fit itself, not only optimize's settings: a rerun with the same settings (its
    # checkpoint removed, another thread count) can end elsewhere, and the mesh must follow.
    key = settings_hash(cfg.export, cfg.prior_ref, done_key(workdir, "optimize"),
                        input_text(workdir, "optim/result.json", "optimize"))
    return cached(workdir, NAME, key, ["mesh.ply", "mesh_canonical.ply"], lambda: _export(cfg, workdir))
