"""Stage ``export``: the fitted shape as meshes, and overlays of its silhouette on the frames.

Marching cubes of the prior at the fitted code over the canonical cube [-1, 1]^3 ->
``mesh_canonical.ply``; the same mesh through the fitted similarity -> ``mesh.ply`` (world
frame of ``cameras.json``); ``overlays/<frame>.png``: each frame with the rendered silhouette
(green) and the observed mask's outline (red), seen by the refined cameras where optimize
refined them.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import torch

import dist_core as dc

from ..formats import read_result, stage_cameras
from ..priors.load import decoder_mesh, load_prior
from .contract import StageResult, cached, done_key, settings_hash
from .observe import observations
from .views import backdrop, overlay, silhouettes, spread

NAME = "export"
KEY_FIGURE = "faces"


def _export(cfg, workdir: Path) -> dict:
    fit = read_result(workdir)
    dec, sim = load_prior(cfg.prior_ref), fit.sim.sim3()
    verts, faces = decoder_mesh(dec, fit.code, cfg.export.resolution)  # as the prior's own report meshes
    dc.export_mesh(workdir / "mesh_canonical.ply", verts, faces)
    with torch.no_grad():
        world = sim.apply(torch.tensor(verts, dtype=torch.float32)).numpy()
    dc.export_mesh(workdir / "mesh.ply", world, faces)
    cams, names = stage_cameras(workdir, refined=True, dtype=torch.float32)
    masks, _ = observations(workdir)
    sel = spread(cams.B, cfg.export.overlays)
    wf = dc.SimilarityField(dec.bind(fit.code), sim)
    rcfg = wf.bounded(cfg.export.tracer.build())
    (workdir / "overlays").mkdir(exist_ok=True)
    for i in sel:
        hit = silhouettes(wf, cams[[int(i)]], rcfg)[0].numpy()
        cv2.imwrite(str(workdir / "overlays" / f"{names[i]}.png"),
                    overlay(backdrop(workdir, names[i]), hit, None if masks is None else masks[i]))
    return {"vertices": int(len(verts)), "faces": int(len(faces)), "overlays": int(len(sel))}


def run(cfg, workdir: Path, progress=None) -> StageResult:
    """Reads ``optim/result.json``, the (refined) cameras, ``observe/masks.npy`` and
    ``frames/``; writes ``mesh_canonical.ply``, ``mesh.ply`` and ``overlays/``."""
    workdir = Path(workdir)
    key = settings_hash(cfg.export, cfg.prior_ref, done_key(workdir, "optimize"))
    return cached(workdir, NAME, key, ["mesh.ply", "mesh_canonical.ply"], lambda: _export(cfg, workdir))
