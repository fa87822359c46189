"""Stage ``export``: the fitted shape as meshes, and overlays of its silhouette on the frames.

Marching cubes of the prior at the fitted code over the canonical cube [-1, 1]^3 ->
``mesh_canonical.ply``; the same mesh through the fitted similarity -> ``mesh.ply`` (world
frame of ``cameras.json``); ``overlays/<frame>.png``: each frame with the rendered silhouette
(green) and the observed mask's outline (red).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

import dist_core as dc

from .observe import load as load_observations
from .poses import load_cameras
from .prior import decoder_mesh, load_prior
from .stage import is_done, mark_done, read_json, settings_hash


def fitted(cfg, workdir: Path):
    res = read_json(Path(workdir) / "optim" / "result.json")
    s = res["sim3"]
    sim = dc.Sim3.from_matrix(s["scale"], torch.tensor(s["R"]), torch.tensor(s["t"]))
    return load_prior(cfg), torch.tensor(res["code"]), sim


def overlay(frame: np.ndarray, hit: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    out = frame.copy()
    out[hit] = (0.45 * out[hit] + 0.55 * np.array([60, 200, 60])).astype(np.uint8)
    if mask is not None:
        edge = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        out[edge] = (0, 0, 255)
    return out


def run(cfg, workdir: Path) -> dict:
    workdir = Path(workdir)
    key = settings_hash(cfg.export, (workdir / "optim" / "result.json").read_text())
    if (done := is_done(workdir, "export", key)) and (workdir / "mesh.ply").exists():
        return done
    dec, code, sim = fitted(cfg, workdir)
    field = dec.bind(code)
    verts, faces = decoder_mesh(dec, code, cfg.export.resolution)  # as the prior's own report meshes
    dc.export_mesh(workdir / "mesh_canonical.ply", verts, faces)
    with torch.no_grad():
        world = sim.apply(torch.tensor(verts, dtype=torch.float32)).numpy()
    dc.export_mesh(workdir / "mesh.ply", world, faces)
    cams, names = load_cameras(workdir, dtype=torch.float32)
    masks, _ = load_observations(workdir)
    sel = np.linspace(0, cams.B - 1, min(cams.B, cfg.export.overlays)).round().astype(int)
    wf = dc.SimilarityField(field, sim)
    rcfg = wf.bounded(dc.TracerConfig.preset("fast"))
    (workdir / "overlays").mkdir(exist_ok=True)
    for i in sel:
        with torch.no_grad():
            hit = dc.render(wf, cams[[int(i)]], rcfg, silhouette=False, normals=False).hit[0].numpy()
        frame = cv2.imread(str(workdir / "frames" / f"{names[i]}.png"))
        cv2.imwrite(str(workdir / "overlays" / f"{names[i]}.png"), overlay(frame, hit, None if masks is None else masks[i]))
    return mark_done(workdir, "export", key, {"vertices": int(len(verts)), "faces": int(len(faces)),
                                              "overlays": int(len(sel))})
