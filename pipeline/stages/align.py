"""Stage ``align``: the initial canonical-to-world similarity, without ground truth.

- centre and size from the masks' visual hull (voxels inside the mask of nearly every view
  that sees them; a view whose mask is clear of its frame's border sees all of space, the
  whole object being in its frame): per heading hypothesis, the centre of the hull's bounding box in that
  hypothesis' canonical axes (as DeepSDF's normalisation centres a shape; a box in the
  world's arbitrary axes, COLMAP's for instance, is off-centre for a rotated object), scaled
  so the canonical unit sphere holds the hull with DeepSDF's 1.03 (estimated masks: their
  unsure pixels, the gap down to the ground, count as object in the carve);
- on an open arc (the cameras' directions leave a gap wider than ``OPEN_ARC_DEG`` about up,
  as a phone's sweep does) the hull is open behind the object and above and below it: views
  from one side at one elevation cannot carve there (a table 0.74 tall came out 1.85, its
  scale 1.39 against 1.00). There a solid fitted to the masks' outlines places each
  hypothesis instead (``fit_solid``: least squares in pixels on the outlines' extents along
  eight image directions), normalised as DeepSDF normalises a shape. Where a box fits
  sharply better at one heading than at others (``solid_heading``: the object has axes), the
  box places it and that heading's four quarter turns are the only hypotheses (twelve
  hand-held scenes: scale 0.95-1.00, centre within 0.01-0.08 of the truth); where none does,
  a round solid or a pedestal (a round top on a square foot, whose heading gives eighth-turn
  hypotheses) places it where it fits the outlines better than the box (three round
  pedestal tables: centre 0.12-0.18 off with a box, 0.013-0.032 now; docs/reconstruction.md,
  "Round objects on open arcs");
- up: the direction perpendicular to the cameras' image x axes (cameras are held level),
  signed by their mean up;
- heading: ``cfg.align.headings`` rotations about up, each scored by the silhouette IoU of
  the prior's mean shape (code 0; its marching-cubes mesh at ``resolution``, ray cast at
  ``image_side``) against the masks; the best is refined by
  ``refine_rounds`` halvings of the step and kept.
Writes ``init.json`` with the similarity, the code and every hypothesis' score.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

import dist_core as dc

from ..config import torch_device
from ..errors import InputError
from ..formats import CAMERAS, Similarity, read_given_start, read_unsure, stage_cameras, write_init
from ..priors.load import decoder_mesh, load_prior
from ..segment import nearest_point, view_votes
from .contract import StageResult, cached, done_key, input_text, settings_hash
from .observe import observations
from .lin import Raycaster
from .views import masks_at, mesh_silhouettes, spread

NAME = "align"
KEY_FIGURE = "best_iou"


def _dilated(cams: dc.Camera, masks: np.ndarray, centre: np.ndarray, voxel: np.ndarray) -> np.ndarray:
    """The masks [N, H, W] each dilated by the projected half-diagonal of a ``voxel`` [3] at
    ``centre`` (pixels, rounded up): a voxel centre projects within that of any pixel the
    voxel covers."""
    import cv2

    depth = np.linalg.norm(cams.centers.numpy() - centre, axis=1)
    radius = np.ceil(cams.K[:, 0].numpy() * np.linalg.norm(voxel) / 2 / depth).astype(int)
    out = np.empty_like(masks, dtype=np.uint8)
    for i, (m, r) in enumerate(zip(masks, radius)):
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        out[i] = cv2.dilate(m.astype(np.uint8), k)
    return out


def _carve(cams: dc.Camera, masks: np.ndarray, lo: np.ndarray, hi: np.ndarray, res: int, agree: float,
           dilate: bool = False):
    """Voxel centres of the box [lo, hi] inside the masks of >= ``agree`` of the views seeing them
    (a view whose mask keeps off its frame's border sees every point: ``view_votes``); with
    ``dilate``, inside the masks dilated by a voxel (``_dilated``): every voxel a mask touches."""
    axes = [np.linspace(lo[i], hi[i], res) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    voxel = (hi - lo) / (res - 1)
    hold = _dilated(cams, masks, (lo + hi) / 2, voxel) if dilate else None
    share = view_votes(pts, masks, cams.K.numpy(), cams.R.numpy(), cams.t.numpy(), max(2, cams.B // 2),
                       whole=True, hold=hold)
    return pts[share >= agree], voxel


def visual_hull(cams: dc.Camera, masks: np.ndarray, res: int = 64, agree: float = 0.9, dilate: bool = False):
    """Voxel centres [V, 3] of the masks' visual hull and the voxel size [3].

    A coarse carve of a generous cube around the point nearest the mask-centroid rays finds
    the object; a second carve of its padded bounding box gives the resolution. ``dilate``:
    both carves keep every voxel the masks touch (``align.hull_dilate``).
    """
    cams = cams.to(dtype=torch.float64)
    H, W = cams.size
    cent = []
    for m in masks:
        ys, xs = np.nonzero(m)
        cent.append([xs.mean() + 0.5, ys.mean() + 0.5] if len(xs) else [W / 2, H / 2])
    o, d, _ = cams.rays(torch.tensor(cent, dtype=torch.float64)[:, None])
    c0 = nearest_point(o[:, 0].numpy(), d[:, 0].numpy())  # of the mask-centroid rays
    dist = np.linalg.norm(cams.centers.numpy() - c0, axis=1).mean()
    half = 1.5 * dist * max(W, H) / (2 * float(cams.K[:, 0].mean()))  # 1.5 half fields of view
    pts, _ = _carve(cams, masks, c0 - half, c0 + half, 48, agree, dilate)
    if len(pts) < 8:
        raise InputError("masks/", "the masks do not agree on any 3D region with these cameras "
                                   "(wrong poses, or masks of different objects?)")
    step = 2 * half / 47
    lo, hi = pts.min(0) - 2 * step, pts.max(0) + 2 * step
    pts, voxel = _carve(cams, masks, lo, hi, res, agree, dilate)
    return pts, voxel


def up_direction(cams: dc.Camera) -> np.ndarray:
    """World up [3]: the direction most nearly perpendicular to every camera's x axis.

    People hold cameras level (little roll), so the image x axes are horizontal whatever the
    path; signed by the cameras' mean up. (The normal of the plane through the camera centres
    assumes an orbit: on 8 frames of a handheld arc it was 24 degrees off.) Falls back to the
    mean camera up when the x axes do not span the horizontal plane (a camera that never turns).
    """
    Rm = cams.R.double().numpy()
    right = Rm[:, 0, :]  # image +x in world coordinates
    cam_up = -Rm[:, 1, :].mean(0)  # image -y in world coordinates
    cam_up /= np.linalg.norm(cam_up)
    w, v = np.linalg.eigh(right.T @ right / len(right))
    if w[1] < 0.02:  # x axes within ~8 degrees of one direction: the null space is a plane
        return cam_up
    n = v[:, 0]
    return n if n @ cam_up > 0 else -n


# The widest gap (degrees) in the cameras' directions about up beyond which the hull is not
# trusted for size: pmo's orbit leaves 15, a phone's 140-degree sweep 220.
OPEN_ARC_DEG = 90.0


def azimuth_gap(centers: np.ndarray, up: np.ndarray, centre: np.ndarray) -> float:
    """The widest gap in degrees between the directions of the camera ``centers`` [N, 3] from
    ``centre`` [3], as seen looking down ``up`` (360 for one camera)."""
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    d = centers - centre
    az = np.sort(np.degrees(np.arctan2(d @ e2, d @ e1)) % 360)
    return float(np.diff(np.concatenate([az, [az[0] + 360]])).max())


# The directions (image x right, y down) along which a solid's outline is matched to a
# mask's: a bounding box's four sides and its four diagonals. The diagonals see what a box
# cannot: a pedestal's foot narrower than its top, a round top that a box's corners overhang.
_DIRECTIONS = np.array([[math.cos(a), math.sin(a)] for a in np.arange(8) * math.pi / 4])


def outline_support(masks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each mask's [N, H, W] support [N, 8] along ``_DIRECTIONS``: the largest d.p over the
    corners p (pixel edges, the frames' convention) of its pixels; and which of them [N, 8]
    bool are free, their extreme inside the frame along d's axes (one on the border says only
    that the object goes on beyond it). Empty masks get no free direction."""
    N, H, W = masks.shape
    support, free = np.zeros((N, 8)), np.zeros((N, 8), bool)
    offset = (_DIRECTIONS > 1e-9).astype(float)  # the pixel corner furthest along each d
    along = np.abs(_DIRECTIONS) > 1e-9
    for i, m in enumerate(masks):
        ys, xs = np.nonzero(m)
        if not len(xs):
            continue
        corners = np.stack([xs, ys], 1)[:, None, :] + offset  # [P, 8, 2]
        reach = (corners * _DIRECTIONS).sum(-1)
        k = reach.argmax(0)
        p = corners[k, np.arange(8)]
        support[i] = reach[k, np.arange(8)]
        inside = (p > 0) & (p < [W, H])
        free[i] = (inside | ~along).all(1)
    return support, free


def _project_support(X: np.ndarray, K: np.ndarray, Rc: np.ndarray, tc: np.ndarray, near: float) -> np.ndarray:
    """The support [N, 8] along ``_DIRECTIONS`` of world points X [P, 3] in N cameras.
    ``dc.Camera.project`` in numpy, for the least-squares loop, with z held at ``near`` or
    beyond so that a corner behind a camera cannot flip to the other side of its image."""
    Xc = np.einsum("nij,pj->npi", Rc, X) + tc[:, None]
    z = np.maximum(Xc[..., 2], near)
    u = K[:, 0, None] * Xc[..., 0] / z + K[:, 2, None]
    v = K[:, 1, None] * Xc[..., 1] / z + K[:, 3, None]
    return (np.stack([u, v], -1) @ _DIRECTIONS.T).max(1)


# The solids an outline is fitted with: the cross-sections of their top and of their foot
# (unit half-sizes, canonical x and z), and whether the foot's half-sizes are free and all
# eight directions matched. A box keeps its foot as wide as its top and is matched on the
# four sides only, the masks' bounding boxes (a free foot let a chair's box drift 0.23 of its
# size off). A round solid (16-gons, within 2% of their ellipses) has a free foot, seen on the
# diagonals, since a pedestal table's is narrower than its top; a pedestal's round top stands
# on a square foot, the hull of a foot of four arms, which gives the heading a round top
# cannot.
_SQUARE = np.array([[i, j] for i in (-1, 1) for j in (-1, 1)], float)
_CIRCLE = np.stack([np.cos(np.arange(16) * math.pi / 8), np.sin(np.arange(16) * math.pi / 8)], 1)
SOLIDS = {"box": (_SQUARE, _SQUARE, False), "round": (_CIRCLE, _CIRCLE, True), "pedestal": (_CIRCLE, _SQUARE, True)}
_SIDES = np.abs(_DIRECTIONS).min(1) < 1e-9


def _solid_points(x: np.ndarray, R: np.ndarray, solid: str) -> np.ndarray:
    """World points [P, 3] of ``SOLIDS[solid]`` with axes R (columns): x = reference point
    [3], the heights of its top and of its foot above and below it, and the half-sizes
    (canonical x, z) of its top and of its foot."""
    top_ring, foot_ring, _ = SOLIDS[solid]

    def layer(ring, y, half):
        return np.stack([ring[:, 0] * half[0], np.full(len(ring), y), ring[:, 1] * half[1]], 1)

    local = np.concatenate([layer(top_ring, abs(x[3]), np.abs(x[5:7])), layer(foot_ring, -abs(x[4]), np.abs(x[7:9]))])
    return x[:3] + local @ R.T


class SolidFit(NamedTuple):
    """A fitted solid normalised as DeepSDF normalises a shape in its axes R: its bounding
    box's world centre [3] and half-sizes [3] along R's axes, 1.03 x its radius about that
    centre (the similarity's scale), and the RMS residual in pixels."""
    centre: np.ndarray
    half: np.ndarray
    scale: float
    rms: float


def fit_solid(cams: dc.Camera, support: np.ndarray, free: np.ndarray, hull: np.ndarray, R: np.ndarray,
              solid: str = "box") -> SolidFit:
    """The ``SOLIDS[solid]`` with axes R (columns, world) whose outline matches the masks'
    ``support`` [N, 8] on their ``free`` directions (``outline_support``), from the ``hull``'s
    [V, 3] bounding box. Least squares in pixels, robust to a few bad masks."""
    from scipy.optimize import least_squares

    K = cams.K.double().numpy()
    Rc, tc = cams.R.double().numpy(), cams.t.double().numpy()
    pc = hull @ R
    lo, hi = pc.min(0), pc.max(0)
    near = 1e-3 * float(np.linalg.norm(hi - lo))
    half = (hi - lo) / 2
    foot = SOLIDS[solid][2]
    used = free if foot else free & _SIDES
    full = (lambda x: x) if foot else (lambda x: np.concatenate([x, x[5:7]]))  # noqa: E731

    def residuals(x):
        return ((_project_support(_solid_points(full(x), R, solid), K, Rc, tc, near) - support) * used).ravel()

    x0 = np.concatenate([R @ ((lo + hi) / 2), half[[1, 1, 0, 2, 0, 2]]])[:9 if foot else 7]
    fit = least_squares(residuals, x0, loss="soft_l1", f_scale=0.01 * max(cams.size))
    local = (_solid_points(full(fit.x), R, solid) - fit.x[:3]) @ R
    mid = (local.min(0) + local.max(0)) / 2
    radius = float(np.linalg.norm(local - mid, axis=1).max())
    return SolidFit(fit.x[:3] + R @ mid, (local.max(0) - local.min(0)) / 2, 1.03 * radius,
                    float(np.sqrt(np.mean(fit.fun[used.ravel()] ** 2))))


# A box fits the outlines this much better at its best heading than at the median one:
# the object has axes (hand-held tables, chairs and cars: 0.06-0.21 from true masks, up to
# 0.48 from estimated ones; round tables 0.81-0.97).
BOX_AXES = 0.5


def solid_heading(cams: dc.Camera, support: np.ndarray, free: np.ndarray, hull: np.ndarray, R_up: np.ndarray,
                  solid: str = "box") -> tuple[float, float, float]:
    """The heading (radians, in [0, pi/2): a square looks the same turned by a quarter) about
    ``R_up``'s y axis at which ``fit_solid``'s ``solid`` fits best; how sharply: its RMS
    residual over the median one of 12 headings 7.5 degrees apart (small: the object has
    axes; near 1: it is round); and that RMS in pixels. Three halvings of the step around the
    best refine it to a degree."""
    rms = lambda th: fit_solid(cams, support, free, hull, R_up @ _yaw(th), solid).rms  # noqa: E731
    step = math.pi / 24
    tried = {k * step: rms(k * step) for k in range(12)}
    typical = float(np.median(list(tried.values())))
    best = min(tried, key=tried.get)
    for _ in range(3):
        step /= 2
        for th in (best - step, best + step):
            tried[th] = rms(th)
        best = min(tried, key=tried.get)
    return best % (math.pi / 2), tried[best] / max(typical, 1e-9), tried[best]


def _yaw(theta: float) -> np.ndarray:
    return dc.so3_exp(torch.tensor([0.0, theta, 0.0], dtype=torch.float64)).numpy()


def _normalisation(hull: np.ndarray, voxel: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, float]:
    """World centre [3] and scale of the hull [V, 3] normalised in the canonical axes R (columns)."""
    pc = hull @ R  # canonical-axis coordinates: R^T x per row
    half = np.abs(voxel @ R) / 2  # the voxel's half extent along those axes (approximately)
    lo, hi = pc.min(0) - half, pc.max(0) + half
    c = (lo + hi) / 2
    radius = np.linalg.norm(pc - c, axis=1).max() + np.linalg.norm(voxel) / 2
    return R @ c, 1.03 * float(radius)


def _given(cfg, workdir: Path) -> dict:
    """The placement the user knows (DIST's sparse-depth and camera experiments)."""
    path = Path(cfg.input) / cfg.align.init_file
    if not path.exists():
        raise InputError(path, "missing: align.source=given reads the start similarity from it")
    sim, code = read_given_start(path)
    L = load_prior(cfg.prior_ref).spec.code_size
    given_code = code is not None
    if code is None:
        code = torch.zeros(L)
    elif code.numel() != L:
        raise InputError(path, f"its code has {code.numel()} values, the prior's {L}")
    write_init(workdir, code, sim, source="given", file=str(path), given_code=given_code)
    return {"source": "given", "best_iou": None, "scale": round(sim.scale, 4)}


def _align(cfg, workdir: Path) -> dict:
    if cfg.align.source == "given":
        return _given(cfg, workdir)
    cams, names = stage_cameras(workdir)
    masks, _ = observations(workdir)
    if masks is None:
        raise InputError(cfg.input, "no masks/: the alignment needs object masks (or the placement: align.source=given)")
    if len(masks) < 2:
        raise InputError(cfg.input, f"the visual hull needs at least 2 views with masks, this input has {len(masks)} "
                                    f"(with the placement known: align.source=given)")
    unsure = read_unsure(workdir)
    # Unsure pixels (estimated masks: the gap down to the ground) count as object in the carve,
    # so that the hull and the similarity reach the ground, and as nothing in the IoU.
    hull, voxel = visual_hull(cams, masks if unsure is None else masks | unsure, cfg.align.hull_resolution,
                               dilate=cfg.align.hull_dilate)
    up = up_direction(cams)
    R_up = dc.rotation_y_to(up)

    dev = torch_device(cfg)
    prior = load_prior(cfg.prior_ref, dev)
    code = torch.zeros(prior.spec.code_size)
    # Every hypothesis sees the same mean shape: mesh it once and ray cast the mesh (canonical
    # frame, each hypothesis' rays mapped into it) instead of sphere tracing the decoder 22
    # times (10.9 of the demo's 11.9 align seconds alone; the IoUs agree to the grid's facets).
    verts, faces = decoder_mesh(prior, code, cfg.align.resolution)
    caster = Raycaster(verts, faces)
    gap = azimuth_gap(cams.centers.double().numpy(), up, hull.mean(0))
    open_arc = gap > OPEN_ARC_DEG
    placement, axes, solids = "hull", None, None
    if open_arc:
        support, free = outline_support(masks if unsure is None else masks | unsure)
        axes = solid_heading(cams, support, free, hull, R_up)
        placement, heading = "box", axes[0]
        if axes[1] >= BOX_AXES:
            # An object without axes, a round pedestal table, leaves a box's corners
            # overhanging its outline in every view, and the box came out 0.12-0.18 of the
            # table's size too high; a round solid places it, on a square foot where that
            # fits better (a foot of four arms: its heading, which the round top lacks). Only
            # where it fits the eight directions better than the box fits its four sides
            # (round tables: 1.5-2.9 px against 7.9-9.6; the demo's chair from estimated
            # masks, not sharp either: 11.5 against 7.3).
            foot, _, foot_rms = solid_heading(cams, support, free, hull, R_up, "pedestal")
            round_rms = fit_solid(cams, support, free, hull, R_up @ _yaw(foot), "round").rms
            solids = {"box": axes[2], "pedestal": foot_rms, "round": round_rms}
            placement = min(solids, key=solids.get)
            heading = foot if placement == "pedestal" else heading
    sel = spread(cams.B, cfg.align.views)
    small = cams.to(dtype=torch.float64)[torch.tensor(sel)]
    small = small.scaled(cfg.align.image_side / max(small.size))
    m = masks_at(masks[sel], small.size).numpy()
    sure = None if unsure is None else ~masks_at(unsure[sel], small.size).numpy()
    hyps = []

    def score(theta: float) -> dict:
        R = R_up @ _yaw(theta)
        if open_arc:
            centre, _, scale, _ = fit_solid(cams, support, free, hull, R, placement)
        else:
            centre, scale = _normalisation(hull, voxel, R)
        sil = mesh_silhouettes(caster, small, scale, R, centre)
        iou = dc.iou(sil if sure is None else sil & sure, m)
        hyps.append({"heading_deg": round(math.degrees(theta) % 360, 2), "heading_rad": theta, "R": R.tolist(),
                     "t": centre.tolist(), "scale": scale, "iou": iou})
        return hyps[-1]

    if placement == "pedestal" or (placement == "box" and axes[1] < BOX_AXES):
        # The object's axes from the solid that fits its outlines (the box: within a degree on
        # the hand-held tables, where the mean shape's IoU was flat to 0.03 over every heading
        # and chose one 17 degrees off); the mean shape picks among the turns that look the
        # same, optimize's probe the ties. A pedestal's foot is square, but its four arms
        # may run along the shape's axes or across them: eighth turns.
        turns = 4 if placement == "box" else 8
        best = max((score(heading + k * 2 * math.pi / turns) for k in range(turns)), key=lambda h: h["iou"])
    else:
        step = 2 * math.pi / cfg.align.headings
        best = max((score(k * step) for k in range(cfg.align.headings)), key=lambda h: h["iou"])
        # Halve the step around the best a few times: the optimiser recovers little rotation, so a
        # start 8 degrees off converged to a wrong shape (Chamfer x1000 23.5 against 1.16).
        for _ in range(cfg.align.refine_rounds):
            step /= 2
            theta = best["heading_rad"]
            best = max([best, score(theta - step), score(theta + step)], key=lambda h: h["iou"])
    write_init(workdir, code, Similarity(best["scale"], np.array(best["R"]), np.array(best["t"])),
               up=up.tolist(), hull_voxels=int(len(hull)), hull_voxel_size=voxel.tolist(), hypotheses=hyps,
               best_heading_deg=best["heading_deg"], best_iou=best["iou"], azimuth_gap_deg=round(gap, 1),
               placement=placement,
               box_axes=None if axes is None else {"heading_deg": round(math.degrees(axes[0]), 2),
                                                   "sharpness": round(axes[1], 3)},
               solids_rms_px=None if solids is None else {k: round(v, 3) for k, v in solids.items()},
               solid_heading_deg=None if axes is None else round(math.degrees(heading), 2))
    return {"best_iou": round(best["iou"], 4), "scale": round(best["scale"], 4), "heading_deg": best["heading_deg"],
            "placement": placement}


def run(cfg, workdir: Path, progress=None) -> StageResult:
    """Reads ``cameras.json`` and ``observe/masks.npy`` (``align.source=given``: the input's
    ``align.init_file`` instead); writes ``init.json``: the start similarity (``sim3``), the
    start code (the prior's mean, 0), and, from the search, the up direction, the visual
    hull's size and every heading hypothesis with its silhouette IoU."""
    workdir = Path(workdir)
    given = Path(cfg.input) / cfg.align.init_file
    key = settings_hash(cfg.align, cfg.prior_ref, input_text(workdir, CAMERAS, "poses"), done_key(workdir, "observe"),
                        given.read_text() if cfg.align.source == "given" and given.exists() else None)
    return cached(workdir, NAME, key, ["init.json"], lambda: _align(cfg, workdir))
