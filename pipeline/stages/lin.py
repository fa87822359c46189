"""The optimize stage's ``method=lin``: a Lin et al.-style photometric mesh optimisation.

Lin, Wang and Lucey 2019 (Photometric Mesh Optimization for Video-Aligned 3D Object
Reconstruction) fit an explicit mesh from a learned shape prior, and a similarity, to a
video by photometric consistency between frames. Here, in the same harness as DIST (the same
inputs, cameras, alignment start, prior, iteration budget, seed, checkpoints and
evaluation), so that the renderer and the loss are the only differences:

- **mesh**: ``lin.variant=code``: marching cubes of the prior at the current code
  (``lin.resolution``; a few thousand vertices), re-extracted every step, the code reaching
  the vertices by the iso-surface derivative (MeshSDF's rule, ``dist_core.meshops``);
  ``lin.variant=vertices`` (Lin's ablation): free offsets from the aligned mean shape's mesh
  with a uniform-Laplacian and an edge-length regulariser;
- **rasterisation** without a GPU: Open3D's ray caster gives each pixel's face and
  barycentric coordinates; the pixel's 3D point is lifted from the face's vertices in torch,
  so it moves with them;
- **loss**: each step takes ``optim.views_per_step`` frames and their partners (the nearest
  other camera centre: the next or previous frame of an orbit), renders the virtual camera
  halfway between the two, projects each covered pixel's point (``optim.rays_per_view`` of
  them; 0: all) into both frames and compares their bilinear colours (L1). A pixel counts only
  where both frames see the same face (a ray from each camera centre to the point meets that
  face first: the occlusion test by face id). ``lin.w_mask`` > 0 (``lin_mask``) adds a
  silhouette term (Lin use no masks): the 2D Chamfer between the projected visible rim edges
  and the mask's outline. Regularisers as Lin's: ``optim.w_code`` * mean((z - z0)^2) from the
  aligned start z0, ``lin.w_scale`` * -log(s / s0) against shrinking, and the free vertices'.

The start: align's best heading, or, where align's headings tie and the fit sees masks
(``lin_mask``), whichever of them fits best in a few of this fit's own steps: the rule DIST's
fit follows (``optimize.choose_heading``), so both start from a heading chosen alike.

Adam with optimize's schedule (``optim.lr_sim``, cosine decay to ``lr_final``), the code's
own rate ``lin.lr_code`` (a tenth of DIST's: see pipeline/config.py) and ``lin.lr_vert`` for
the free vertices.
"""
from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import torch

import dist_core as dc
from dist_core import losses, meshops

from ..errors import InputError
from ..formats import (CAMERAS, REFINED_CAMERAS, Similarity, read_cameras, read_frame, read_frame_index, read_init,
                       write_fit_log, write_mesh, write_result)
from ..priors.load import decoder_mesh, load_prior
from .observe import observations

INVALID = np.uint32(0xFFFFFFFF)  # Open3D's id of no face
MESH = "optim/mesh_canonical.ply"  # the free-vertex variant's mesh (export takes it as it is)
CKPT_LAYOUT = 1


class Raycaster:
    """Open3D's ray caster over one world-frame mesh (verts [V, 3], faces [F, 3])."""

    def __init__(self, verts: np.ndarray, faces: np.ndarray):
        import open3d as o3d
        import open3d.core as o3c

        self._o3c = o3c
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3c.Tensor(np.ascontiguousarray(verts, np.float32)),
                                 o3c.Tensor(np.ascontiguousarray(faces, np.uint32)))

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First hits of rays [N, 3] + [N, 3] (unit): face id [N] int64 (-1: none),
        barycentrics [N, 2], distance [N] (inf: none)."""
        rays = np.concatenate([origins, dirs], 1).astype(np.float32)
        r = self.scene.cast_rays(self._o3c.Tensor(rays))
        fid = r["primitive_ids"].numpy()
        face = np.where(fid == INVALID, -1, fid.astype(np.int64))
        return face, r["primitive_uvs"].numpy().astype(np.float64), r["t_hit"].numpy().astype(np.float64)

    def pixels(self, cam: dc.Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One camera's pixel centres, row-major: face id [H*W], barycentrics [H*W, 2] and the
        pixels' coordinates [H*W, 2]."""
        uv = cam.pixel_grid().reshape(1, -1, 2).to(cam.K.dtype)
        o, d, _ = cam.rays(uv)
        face, bary, _ = self.cast(o[0].double().numpy(), d[0].double().numpy())
        return face, bary, uv[0].double().numpy()

    def sees(self, centre: np.ndarray, points: np.ndarray, faces: np.ndarray, tol: float) -> np.ndarray:
        """Whether a ray from ``centre`` [3] to each point [N, 3] meets the point's own face
        ``faces`` [N] first, or a surface no nearer than the point (within ``tol`` of its
        distance: a point on an edge may be met on the face next to its own)."""
        ray = points - centre
        dist = np.linalg.norm(ray, axis=1)
        face, _, t = self.cast(np.broadcast_to(centre, ray.shape), ray / np.maximum(dist, 1e-12)[:, None])
        return (face == faces) | (t >= dist * (1 - tol))


def mask_outline(mask: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """At most ``n`` points [K, 2] (pixel coordinates, centres at +0.5) of the mask's outer
    outline."""
    cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pts = np.concatenate([c[:, 0] for c in cs]).astype(np.float64) + 0.5 if cs else np.zeros((0, 2))
    return pts[rng.choice(len(pts), n, replace=False)] if len(pts) > n else pts


def chamfer_2d(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric mean nearest-point distance between point sets a [N, 2] and b [M, 2]."""
    if not len(a) or not len(b):
        return a.sum() * 0
    d = torch.cdist(a, b.to(a.dtype), compute_mode="donot_use_mm_for_euclid_dist")  # exact at 0
    return d.min(1).values.mean() + d.min(0).values.mean()


def pair_photometric(world: torch.Tensor, faces: torch.Tensor, rc: Raycaster, cam_a: dc.Camera, cam_b: dc.Camera,
                     rgb_a: torch.Tensor, rgb_b: torch.Tensor, rays: int, rng: np.random.Generator, tol: float):
    """Lin's photometric term for one pair of frames: the mesh (world verts [V, 3] with
    gradients, faces [F, 3] long, ``rc`` its ray caster) seen by the virtual camera halfway
    between ``cam_a`` and ``cam_b`` (one view each); each covered pixel's point (``rays`` of
    them at random; 0: all) projected into both frames, where it must be seen on its own face;
    colours rgb [H, W, 3] in [0, 1] sampled bilinearly. Returns (the mean L1 over the pixels
    that count, None when none does; how many counted; how many were covered)."""
    virt = meshops.halfway(cam_a, cam_b)
    face, bary, _ = rc.pixels(virt)
    pix = np.flatnonzero(face >= 0)
    if rays and len(pix) > rays:
        pix = rng.choice(pix, rays, replace=False)
    if not len(pix):
        return None, 0, 0
    p = meshops.lift(world, faces, torch.as_tensor(face[pix]), torch.as_tensor(bary[pix]))
    pn = p.detach().numpy()
    ok = np.ones(len(pix), bool)
    cols = []
    for cam, rgb in ((cam_a, rgb_a), (cam_b, rgb_b)):
        ok &= rc.sees(cam.centers[0].double().numpy(), pn, face[pix], tol)
        uv, z = cam.project(p[None].to(cam.K.dtype))
        H, W = cam.size
        u, v = uv[0, :, 0].detach().numpy(), uv[0, :, 1].detach().numpy()
        ok &= (z[0].detach().numpy() > 0) & (u >= 0) & (u <= W) & (v >= 0) & (v <= H)
        cols.append(losses.sample_image(rgb[None].to(uv.dtype), uv)[0])
    if not ok.any():
        return None, 0, len(pix)
    m = torch.as_tensor(ok)
    return (cols[0] - cols[1]).abs().mean(-1)[m].mean(), int(ok.sum()), len(pix)


class LinProblem:
    """Frames, cameras, masks and the prior for the Lin-style fit."""

    def __init__(self, cfg, workdir: Path):
        self.cfg = cfg
        if not read_frame_index(workdir).colour:
            raise InputError(Path(cfg.input), "method=lin compares colours between frames: the input has no colour")
        posed = read_cameras(workdir / CAMERAS)
        self.cams, self.names = posed.camera(torch.float64), posed.names
        if self.cams.B < 2:
            raise InputError(Path(cfg.input), "method=lin compares frames in pairs: it needs at least 2 views")
        frames = np.stack([read_frame(workdir, n, rgb=True) for n in self.names])
        self.rgb = torch.tensor(frames.astype(np.float32) / 255)  # [N, H, W, 3]
        C = self.cams.centers
        self.partner = (torch.cdist(C, C) + torch.eye(len(C), dtype=C.dtype) * 1e9).argmin(1)
        masks, _ = observations(workdir)
        self.masks = masks if cfg.lin.w_mask > 0 else None
        if cfg.lin.w_mask > 0 and masks is None:
            raise InputError(Path(cfg.input), "lin.w_mask > 0 fits the silhouette: the input has no masks/ "
                                              "(or observe.masks=none)")
        self.prior = load_prior(cfg.prior_ref)
        self.outlines: dict[int, torch.Tensor] = {}

    def outline(self, v: int) -> torch.Tensor:
        """View v's mask outline points [K, 2] (drawn once, seeded by the view: a resumed run
        sees the same ones)."""
        if v not in self.outlines:
            self.outlines[v] = torch.tensor(mask_outline(self.masks[v], 1000, np.random.default_rng(v)))
        return self.outlines[v]

    def mesh(self, code: torch.Tensor, base: tuple | None, offsets: torch.Tensor | None):
        """The canonical mesh: (verts [V, 3] with gradients, faces [F, 3] int64)."""
        if base is not None:
            verts, faces = base
            return verts + offsets, faces
        v0, faces = decoder_mesh(self.prior, code.detach(), self.cfg.lin.resolution)
        if not len(faces):
            return torch.zeros((0, 3), dtype=torch.float64), faces
        verts = meshops.iso_vertices(self.prior.bind(code), torch.tensor(v0, dtype=torch.float32))
        return verts.double(), faces

    def loss(self, code, sim, base, offsets, rng: np.random.Generator, edges0=None):
        """Total loss, its terms (floats) and the share of virtual-view pixels that passed the
        occlusion test."""
        o, lc = self.cfg.optim, self.cfg.lin
        verts, faces = self.mesh(code, base, offsets)
        terms: dict[str, torch.Tensor] = {}
        if not len(faces):
            raise InputError("lin.resolution", "the prior's mesh at the current code is empty")
        world = sim.apply(verts.float()).double()
        wnp = world.detach().numpy()
        rc = Raycaster(wnp, faces)
        ft = torch.as_tensor(faces, dtype=torch.long)
        views = rng.choice(self.cams.B, min(o.views_per_step, self.cams.B), replace=False)
        photo, sil, used, covered = [], [], 0, 0
        for a in views.tolist():
            b = int(self.partner[a])
            loss, n_ok, n = pair_photometric(world, ft, rc, self.cams[[a]], self.cams[[b]], self.rgb[a], self.rgb[b],
                                             o.rays_per_view, rng, lc.occlusion_tol)
            used, covered = used + n_ok, covered + n
            if loss is not None:
                photo.append(loss)
            if self.masks is not None:
                for c in (a, b):
                    sil.append(self._silhouette(c, world, wnp, faces, rc))
        zero = world.sum() * 0
        terms["photo"] = lc.w_photo * (torch.stack(photo).mean() if photo else zero)
        if self.masks is not None:
            terms["silhouette"] = lc.w_mask * torch.stack(sil).mean()
        if base is None:  # Lin's ||z - z0||^2, as DIST's mean form (z0: the aligned start)
            terms["code"] = o.w_code * losses.code_regularizer(code - self.code0)
        else:
            edges, len0 = edges0
            terms["laplacian"] = lc.w_lap * meshops.uniform_laplacian(verts, edges).pow(2).sum(-1).mean() / len0 ** 2
            terms["edges"] = lc.w_edge * ((meshops.edge_lengths(verts, edges) - len0) / len0).pow(2).mean()
        # Lin's scale prior, -log(s / s0): the photometric loss alone lets a mesh shrink onto
        # the pixels its frames agree on.
        terms["scale"] = -lc.w_scale * (sim.log_scale - self.log_scale0).sum()
        return sum(terms.values()), {k: float(v) for k, v in terms.items()}, used / max(covered, 1)

    def _silhouette(self, c: int, world, wnp, faces, rc: Raycaster) -> torch.Tensor:
        """2D Chamfer (in units of the image's longer side) between the visible rim edges'
        midpoints of the mesh in view ``c`` and the mask's outline."""
        cam = self.cams[[c]]
        centre = cam.centers[0].numpy()
        rim = meshops.rim_edges(wnp, faces, centre)
        mid = 0.5 * (world[rim[:, 0]] + world[rim[:, 1]])
        if len(mid):
            keep = rc.sees(centre, mid.detach().numpy(), np.full(len(mid), -2), 2e-2)
            mid = mid[torch.as_tensor(keep)]
        uv, _ = cam.project(mid[None])
        side = float(max(cam.size))
        return chamfer_2d(uv[0] / side, self.outline(c) / side)


def _state(code, sim, offsets) -> dict:
    return {"code": code.detach().clone(), "sim": [p.detach().clone() for p in sim.parameters()],
            "offsets": None if offsets is None else offsets.detach().clone()}


def _lin_optimizer(cfg, code, sim, offsets):
    """Adam over whatever is free: the code (or the vertex offsets) and the similarity, whose
    translation moves in canonical units as in DIST's fit."""
    lc = cfg.lin
    groups = [{"params": [code], "base_lr": lc.lr_code},
              {"params": [sim.log_scale, sim.rot], "base_lr": cfg.optim.lr_sim},
              {"params": [sim.trans], "base_lr": cfg.optim.lr_sim * float(sim.scale.detach())}]
    if offsets is not None:
        groups.append({"params": [offsets], "base_lr": lc.lr_vert})
    groups = [g for g in groups if g["params"][0].requires_grad]
    if not groups:
        raise InputError("optim.freeze_code", "with optim.freeze_sim nothing is left for method=lin to optimise")
    for g in groups:
        g["lr"] = g["base_lr"]
    return torch.optim.Adam(groups)


def fit(cfg, workdir: Path, key: str, progress=None) -> dict:
    """Run the fit; writes ``optim/result.json`` (and ``optim/mesh_canonical.ply`` for the
    free-vertex variant), ``optim/log.csv`` and a resumable checkpoint."""
    from .optimize import (_load_checkpoint, _params, _save, _set_lr, choose_heading, heading_summary,  # one harness
                           probe_steps, tied_start)

    lc = cfg.lin
    if lc.variant not in ("code", "vertices"):
        raise InputError("lin.variant", f"must be code or vertices, got {lc.variant!r}")
    prob = LinProblem(cfg, workdir)
    (workdir / "optim").mkdir(exist_ok=True)
    init = read_init(workdir)
    base = edges0 = None
    if lc.variant == "vertices":  # the mesh of the aligned mean code, in canonical coordinates
        v0, faces = decoder_mesh(prob.prior, init.code, lc.resolution)
        base = (torch.tensor(v0, dtype=torch.float64), faces)
        edges, _ = meshops.mesh_edges(faces)
        edges0 = (edges, float(meshops.edge_lengths(base[0], edges).mean()))

    def start(at: Similarity):
        """Parameters and optimiser from the aligned code at ``at``; the scale prior's s0 is
        its scale."""
        code, sim = _params(at, init.code, cfg)
        prob.log_scale0, prob.code0 = sim.log_scale.detach().clone(), init.code.detach().clone()
        offsets = None if base is None else torch.zeros_like(base[0], requires_grad=True)
        if offsets is not None:
            code.requires_grad_(False)
        return code, sim, offsets, _lin_optimizer(cfg, code, sim, offsets)

    def probe(at: Similarity, rng: np.random.Generator) -> list[float]:  # for choose_heading, as DIST's
        code, sim, offsets, opt = start(at)
        return probe_steps(cfg, opt, lambda: prob.loss(code, sim, base, offsets, rng, edges0)[0])

    ckpt, notes = _load_checkpoint(workdir, key, "cpu")  # Open3D casts on the CPU: lin stays there
    resumed = ckpt is not None and ckpt.get("lin_layout") == CKPT_LAYOUT
    if resumed:
        headings = ckpt.get("headings")
        at = tied_start(init, headings).sim
    else:
        tied, headings = choose_heading(cfg, init, prob.masks is not None, probe, progress)
        at = tied.sim
    code, sim, offsets, opt = start(at)
    t0 = time.perf_counter()
    if resumed:
        st = ckpt["state"]
        code.data.copy_(st["code"])
        for p, v in zip(sim.parameters(), st["sim"]):
            p.data.copy_(v)
        if offsets is not None:
            offsets.data.copy_(st["offsets"])
        opt.load_state_dict(ckpt["opt"])
        rng = np.random.default_rng()
        rng.bit_generator.state = ckpt["rng"]
        start_it, rows, elapsed = ckpt["it"], ckpt["rows"], ckpt["elapsed"]
    else:
        rng, start_it, rows, elapsed = np.random.default_rng(cfg.seed), 0, [], 0.0
    from .optimize import CKPT_LAYOUT as OPT_LAYOUT

    for it in range(start_it, cfg.optim.iters):
        _set_lr(cfg, opt, it)
        loss, terms, seen = prob.loss(code, sim, base, offsets, rng, edges0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        rows.append({"iter": it, "loss": float(loss), **terms, "visible": round(seen, 4), "scale": float(sim.scale),
                     "seconds": round(elapsed + time.perf_counter() - t0, 2)})
        if progress:
            progress(it + 1, cfg.optim.iters, f"loss {rows[-1]['loss']:.4f} visible {seen:.2f}")
        if (it + 1) % cfg.optim.ckpt_every == 0 or it + 1 == cfg.optim.iters:
            _save(workdir, {"key": key, "layout": OPT_LAYOUT, "lin_layout": CKPT_LAYOUT, "it": it + 1,
                            "state": _state(code, sim, offsets), "opt": opt.state_dict(),
                            "rng": rng.bit_generator.state, "rows": rows, "headings": headings,
                            "elapsed": elapsed + time.perf_counter() - t0})
    write_fit_log(workdir, rows)
    (workdir / REFINED_CAMERAS).unlink(missing_ok=True)  # from an earlier run with refine_cameras
    extra = {}
    if base is not None:
        write_mesh(workdir / MESH, (base[0] + offsets).detach().numpy(), base[1])
        extra["mesh"] = MESH
    write_result(workdir, code, Similarity.of(sim), method="lin", variant=lc.variant, iters=cfg.optim.iters,
                 final_loss=rows[-1]["loss"] if rows else None, used_depth=False, used_masks=prob.masks is not None,
                 seconds=round(elapsed + time.perf_counter() - t0, 2), headings=headings, **extra)
    return {"method": "lin", "variant": lc.variant, "iters": cfg.optim.iters,
            "final_loss": rows[-1]["loss"] if rows else None, "used_depth": False, "mean_iou": None,
            "warnings": notes, "earlier_seconds": round(elapsed, 2), **heading_summary(headings)}
