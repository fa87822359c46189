"""Stage ``optimize``: fit the shape code and the canonical-to-world similarity to the frames.

Adam on the losses the observations allow: DIST's silhouette loss where masks exist, the
depth loss where depth exists (only with given, metric poses: COLMAP's world has no metric
scale), DIST's photometric warp to each view's nearest neighbour (colour at the rendered
points against the neighbour's frame where the neighbour's render agrees on the depth; by
default beside the masks of colour frames without depth, ``photo_weight``), and the code
regulariser.

Each step renders ``views_per_step`` random views with the ``optim.tracer`` settings:
``rays_per_view`` pixels of the full frames, ``boundary_frac`` of them drawn from a band
around the mask's outline (where the silhouette loss lives; thin parts such as chair legs
vanish in a downsampled image) and, with depth, ``depth_frac`` of them from the pixels with
depth (every one when fewer: 20 points of a 320x240 frame would otherwise reach a step of
1,024 uniform rays 0.27 times on average), or, with ``rays_per_view: 0``, whole images resized to
``image_side``. With ``refine_cameras`` each camera also gets a pose update (rotation,
translation in its own frame; ``lr_cam``, kept small by ``w_cam``), and the refined cameras
go to ``optim/cameras.json``. The start similarity is align's best heading or, where
others tie with it and the fit sees masks, whichever of them fits best in ``HEADING_STEPS``
steps (``heading_candidates``). The start code is the aligned mean code or, with
``start_candidates``, the best by silhouette IoU of it and that many of the prior's training
codes. Restarts: the start code and ``restarts`` random codes each run ``restart_iters``
steps; the lowest loss continues.

A checkpoint every ``ckpt_every`` steps holds everything the loop needs (code, similarity,
camera updates, Adam moments, the view sampler's state), so a killed run resumes and ends
where an uninterrupted one would. With ``keep_best``, the last state gives way to the
validated one (every ``val_every`` steps, and the start) with the highest silhouette IoU
over ``val_views`` fixed whole views when that beats the last one's by more than
``keep_best_margin``: a guard against a fit that runs away (the demo's armchair, before the
deepest-f silhouette: IoU 0.56 to 0.30), not a selector, since IoUs at ``image_side`` differ
by ~0.01 between equally good states (chair 10000: kept step 50 at 0.803 over the last at
0.792 turned Chamfer x1000 1.01 into 1.51).
"""
from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import torch

import dist_core as dc
from dist_core import losses

from ..config import torch_device
from ..errors import InputError
from ..formats import (CAMERAS, REFINED_CAMERAS, Fit, Similarity, read_cameras, read_frame, read_frame_index, read_init,
                       read_unsure, write_cameras, write_fit_log, write_result)
from ..priors.load import load_prior
from . import deepsdf, lin
from .contract import StageResult, cached, done_summary, input_text, settings_hash
from .observe import observations
from .views import backdrop, masks_at, overlay, spread

NAME = "optimize"
KEY_FIGURE = "mean_iou"


def outline_band(masks: np.ndarray, frac: float = 0.015) -> list[np.ndarray]:
    """Flat pixel indices of each mask's outline band [N, H, W] -> N arrays: pixels within
    ``frac`` of the longer side (at least 1 px) of a pixel of the other value."""
    k = max(1, round(frac * max(masks.shape[1:])))
    kern = np.ones((2 * k + 1, 2 * k + 1), np.uint8)
    return [np.flatnonzero(cv2.dilate(m, kern) != cv2.erode(m, kern)) for m in (masks > 0.5).astype(np.uint8)]


def ray_weights(pix: np.ndarray, n_pixels: int, parts: list[tuple[int, np.ndarray | None]]) -> np.ndarray:
    """The weight [N] of each of ``pix`` [N], drawn from a mixture of ``parts`` (count, support:
    that many draws uniform over those flat indices; None: every pixel), that makes a weighted
    mean over the draws an unbiased estimate of the mean over all ``n_pixels``: 1 / (n_pixels
    x the pixel's chance per draw). (Sparse depth, every point once, counts as drawn.)"""
    total = sum(c for c, _ in parts)
    dens = np.zeros(len(pix))
    for c, support in parts:
        if c:
            dens += c / total * (1.0 if support is None else n_pixels / len(support) * np.isin(pix, support))
    return 1 / dens


def pixel_uv(pix: torch.Tensor, width: int) -> torch.Tensor:
    """Flat pixel indices [..., N] (row-major) -> their centres' coordinates uv [..., N, 2]."""
    return torch.stack([pix % width, pix // width], -1).double() + 0.5


CKPT, CKPT_PREV = "optim/ckpt.pt", "optim/ckpt.prev.pt"  # the last checkpoint and the one before
RESUME_FILES = (CKPT, CKPT_PREV)  # what force=[optimize] deletes so that it starts over
CKPT_LAYOUT = 5  # bumped when the checkpoint's content changes (5: the start code's choice)


# The warp's weight by default, by where the masks come from (docs/reconstruction.md, "The warp
# by default"): given masks are right, and a strong warp trades their thin parts for colour;
# estimated ones are wrong in places (a chair's lower legs lost to the ground), where the
# colours are the better witness.
AUTO_PHOTO = {"given": 0.03, "estimated": 0.1}
# Estimated masks whose views agree with the hull they span (segment.hull_agreement) pin the
# shape down as given ones do: the warp gets the given masks' weight (docs/reconstruction.md,
# "The warp's weight by the masks' hull agreement"; the cars of the mask experiment, 0.77 to
# 0.81, against 0.62 to 0.68 for chairs and tables).
AGREEING_HULL = 0.72


def photo_weight(cfg, colour: bool, masks: str | None, depth: bool, views: int,
                 agreement: float | None = None) -> float:
    """The photometric warp's weight: ``optim.w_photo`` where set, else ``AUTO_PHOTO[masks]``
    for colour frames fitted to masks (``masks``: "given", "estimated" or None) without depth
    (two views or more: the warp needs a partner), else 0; estimated masks whose
    ``agreement`` with their hull is at least ``AGREEING_HULL`` count as given. Beside the
    masks the warp keeps surface they cannot see (a backrest between its slats); with depth
    the depth does that, and metric depth beats colour."""
    if cfg.optim.w_photo is not None:
        return float(cfg.optim.w_photo)
    if masks == "estimated" and agreement is not None and agreement >= AGREEING_HULL:
        masks = "given"
    return AUTO_PHOTO[masks] if colour and masks and not depth and views >= 2 else 0.0


class Problem:
    """Views, observations and the prior at the optimisation's image size."""

    def __init__(self, cfg, workdir: Path):
        self.cfg = cfg
        self.dev = dev = torch_device(cfg)
        posed = read_cameras(workdir / CAMERAS)
        cams, self.names, self.poses_source = posed.camera(torch.float32).to(dev), posed.names, posed.source
        self.posed_K = torch.tensor(posed.Ks, dtype=torch.float64)  # exact, for the refined cameras' file
        masks, depth = observations(workdir)
        if cfg.optim.w_sil <= 0:  # the masks placed the object (align) but the fit does not see them
            masks = None
        factor = cfg.optim.image_side / max(cams.size)
        self.full_cams, self.cams = cams, cams.scaled(factor)
        size = self.cams.size
        self.masks = None if masks is None else masks_at(masks, size).to(dev)
        self.full_masks = None if masks is None else torch.tensor(masks > 0.5, device=dev)
        # Estimated masks' unsure pixels (the gap down to the ground) add nothing to the loss.
        unsure = None if masks is None else read_unsure(workdir)
        self.full_sure = None if unsure is None else torch.tensor(~unsure, device=dev)
        self.sure = None if unsure is None else ~masks_at(unsure, size).to(dev)
        self.use_depth = depth is not None and self.poses_source != "colmap" and cfg.optim.w_depth > 0
        self.depth = self.full_depth = None
        if self.use_depth:
            self.full_depth = torch.tensor(depth, device=dev)
            # Nearest sampling keeps sparse depth sparse; missing pixels stay 0.
            self.depth = torch.nn.functional.interpolate(self.full_depth[:, None], size=size, mode="nearest")[:, 0]
        self.band = outline_band(masks) if masks is not None else None
        # Pixels with depth, so that a step sees sparse depth (20 points of 77K pixels) at all.
        self.depth_pix = [np.flatnonzero(d > 0) for d in depth] if self.use_depth else None
        colour = read_frame_index(workdir).colour
        # observe writes unsure.npy beside estimated masks only.
        source = None if self.masks is None else "estimated" if unsure is not None else "given"
        agreement = (done_summary(workdir, "observe") or {}).get("hull_agreement")
        self.w_photo = photo_weight(cfg, colour, source, self.use_depth, len(self.names), agreement)
        self.use_photo = self.w_photo > 0
        if self.use_photo:
            if not colour:  # only a weight given can ask for it here
                raise InputError("optim.w_photo", "the photometric term needs colour frames; this input has depth "
                                                  "or masks alone")
            self._photometric(workdir)
        self.prior = load_prior(cfg.prior_ref, dev)
        self.rcfg = cfg.optim.tracer.build()

    def _photometric(self, workdir: Path) -> None:
        """Colours at full and optimisation size, and each view's partner: the nearest other
        camera centre (most overlap, fewest occlusions)."""
        imgs = np.stack([read_frame(workdir, n, rgb=True) for n in self.names])
        self.full_rgb = torch.tensor(imgs.astype(np.float32) / 255, device=self.dev)
        h, w = self.cams.size
        self.small_rgb = torch.nn.functional.interpolate(self.full_rgb.permute(0, 3, 1, 2), size=(h, w),
                                                         mode="area").permute(0, 2, 3, 1)
        C = self.full_cams.centers.double()
        dist = torch.cdist(C, C) + torch.eye(len(C), dtype=C.dtype, device=C.device) * 1e9
        self.partner = dist.argmin(1)

    def sample(self, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """The step's views [V], pixel indices [V, N] (None: whole downsampled images) and,
        with ``unbiased``, each ray's weight [V, N]: 1 / (HW x its pixel's chance per draw)."""
        o = self.cfg.optim
        views = torch.tensor(rng.choice(self.cams.B, min(o.views_per_step, self.cams.B), replace=False), device=self.dev)
        if not o.rays_per_view:
            return views, None, None
        H, W = self.full_cams.size
        n_band = round(o.rays_per_view * o.boundary_frac) if self.band is not None else 0
        n_depth = round(o.rays_per_view * o.depth_frac) if self.depth_pix is not None else 0
        pix, weight = [], []
        for v in views.tolist():
            band = self.band[v] if self.band is not None and len(self.band[v]) else np.arange(H * W)
            dp = self.depth_pix[v] if n_depth else np.zeros(0, np.int64)
            # Sparse depth: every point once; else a random draw (the uniform rays fill the rest).
            deep = dp if len(dp) <= n_depth else dp[rng.integers(0, len(dp), n_depth)]
            n_uni = o.rays_per_view - n_band - len(deep)
            uni = rng.integers(0, H * W, n_uni)
            p = np.concatenate([uni, band[rng.integers(0, len(band), n_band)], deep])
            pix.append(p)
            if o.unbiased:
                weight.append(ray_weights(p, H * W, [(n_uni, None), (n_band, band), (len(deep), dp)]))
        w = torch.tensor(np.stack(weight), dtype=torch.float32, device=self.dev) if weight else None
        return views, torch.tensor(np.stack(pix), device=self.dev), w

    def field(self, code, sim):
        return dc.SimilarityField(self.prior.bind(code), sim)

    def render(self, wf: dc.SimilarityField, cams: dc.Camera, **kw) -> dc.RenderOutput:
        """``wf`` rendered with the stage's tracer, bounded by the world image of the
        canonical unit sphere."""
        return dc.render(wf, cams, wf.bounded(self.rcfg), **kw)

    def views(self, cams: dc.Camera, views, delta):
        """cams[views], moved by the per-camera pose updates delta [B, 6] when refined."""
        return cams[views] if delta is None else cams[views].updated(delta[views].to(cams.K.dtype))

    def loss(self, code, sim, views, pix=None, weight=None, delta=None):
        """Total loss, its terms, the IoU of the rendered pixels and the render.
        pix: flat pixel indices [V, N] of the full frames, or None for whole small images;
        weight: the rays' weights [V, N] in the silhouette loss (``sample``), or None;
        delta: per-camera pose updates [B, 6] (``refine_cameras``) or None."""
        wf = self.field(code, sim)
        if pix is None:
            mask = None if self.masks is None else self.masks[views]
            sure = None if self.sure is None else self.sure[views]
            out = self.render(wf, self.views(self.cams, views, delta), normals=False,
                              background=None if mask is None else ~mask)
            depth = None if self.depth is None else self.depth[views]
            rgb = self.small_rgb[views] if self.use_photo else None
        else:
            uv = pixel_uv(pix, self.full_cams.size[1]).to(self.full_cams.K.dtype)
            take = lambda a: None if a is None else torch.gather(a[views].flatten(1), 1, pix)  # noqa: E731
            mask, depth, sure = take(self.full_masks), take(self.full_depth), take(self.full_sure)
            out = self.render(wf, self.views(self.full_cams, views, delta), uv=uv, normals=False,
                              background=None if mask is None else ~mask)
            rgb = self.full_rgb[views].flatten(1, 2)[torch.arange(len(views), device=pix.device)[:, None], pix] if self.use_photo else None
        terms = {"code": self.cfg.optim.w_code * losses.code_regularizer(code)}
        if mask is not None:
            # In canonical units (world SDF values are s times canonical ones), so the margin's
            # weight does not depend on the size of COLMAP's world. A miss costs its distance,
            # a false hit the margin plus its depth (render's ``background``).
            s = sim.scale.detach()
            w = sure if weight is None else weight if sure is None else weight * sure
            terms["silhouette"] = self.cfg.optim.w_sil * losses.silhouette_loss(
                out, mask, margin=1e-2 * s, miss_weight=self.cfg.optim.w_miss, weight=w) / s
        if depth is not None:
            terms["depth"] = self.cfg.optim.w_depth * losses.depth_loss(out, depth)
        if self.use_photo:
            v2 = self.partner[views]
            cam2 = self.views(self.cams, v2, delta)
            with torch.no_grad():  # the partner's depth only decides visibility (DIST's warp)
                o2 = self.render(wf, cam2, silhouette=False, normals=False)
            depth2 = torch.where(o2.hit, o2.depth, torch.zeros_like(o2.depth))
            # Colours at one resolution: full-frame pixels against the partner's full frame,
            # whole small images against its small one (the depth stays at image_side).
            full = pix is not None
            img2 = self.full_rgb[v2] if full else self.small_rgb[v2]
            cam2c = self.views(self.full_cams, v2, delta) if full else cam2
            terms["photo"] = self.w_photo * losses.warp_loss(out, cam2c, rgb, img2, depth2)
        if delta is not None:  # pose updates stay small: SfM is right up to noise
            terms["cameras"] = self.cfg.optim.w_cam * delta.pow(2).sum(1).mean()
        iou = float("nan") if mask is None else dc.iou(out.hit if sure is None else out.hit & sure, mask)
        return sum(terms.values()), terms, iou, out


def _params(start: Similarity, code0: torch.Tensor, cfg=None):
    """The optimised tensors: the code [L] and the similarity's parameters, from a start;
    those ``optim.freeze_code`` / ``freeze_sim`` keep take no gradient."""
    sim = start.sim3().to(code0.device)
    o = None if cfg is None else cfg.optim
    code = code0.clone().requires_grad_(not (o and o.freeze_code))
    for p in sim.parameters():
        p.requires_grad_(not (o and o.freeze_sim))
    return code, sim


def _optimizer(cfg, code, sim, delta=None):
    """Adam; each group keeps its configured rate in ``base_lr`` and the steps of its linear
    warm-up in ``warmup`` (``_set_lr`` schedules from them). The similarity's translation moves
    in canonical units (its rate times the initial scale), so a COLMAP world of any size
    converges alike."""
    o = cfg.optim
    groups = [{"params": [code], "base_lr": o.lr_code, "warmup": o.code_warmup},
              {"params": [sim.log_scale, sim.rot], "base_lr": o.lr_sim},
              {"params": [sim.trans], "base_lr": o.lr_sim * float(sim.scale.detach())}]
    if delta is not None:
        groups.append({"params": [delta], "base_lr": o.lr_cam})
    groups = [g for g in groups if g["params"][0].requires_grad]  # optim.freeze_code / freeze_sim
    if not groups:
        raise InputError("optim.freeze_code", "with optim.freeze_sim and fixed cameras nothing is left to optimise "
                                              "(optim.refine_cameras=true estimates the cameras)")
    for g in groups:
        g.setdefault("warmup", 0)
        g["lr"] = g["base_lr"]
    return torch.optim.Adam(groups)


def _camera_delta(cfg, n_views: int, device):
    """Per-camera pose updates [B, 6] = (rotation, translation), zero at the start; None when
    the cameras stay fixed."""
    return torch.zeros(n_views, 6, requires_grad=True, device=device) if cfg.optim.refine_cameras else None


def _set_lr(cfg, opt, it: int) -> None:
    """Cosine decay from the configured rates to ``lr_final`` times them at the last step: the
    late steps average out the noise of the few views and rays each step sees. A group with a
    ``warmup`` (the code's, ``code_warmup``) also ramps up linearly from 0 over that many steps,
    so that the similarity settles before the shape bends to a misaligned view."""
    o = cfg.optim
    k = o.lr_final + (1 - o.lr_final) * 0.5 * (1 + np.cos(np.pi * it / max(1, o.iters - 1)))
    for g in opt.param_groups:
        n = g.get("warmup", 0)  # checkpoints from before the warm-up carry no such key
        g["lr"] = g["base_lr"] * k * (min(1.0, it / n) if n > 0 else 1.0)


def _state(code, sim, delta) -> dict:
    """A copy of what is optimised: code [L], similarity parameters, camera updates [B, 6]."""
    return {"code": code.detach().clone(), "sim": [p.detach().clone() for p in sim.parameters()],
            "delta": None if delta is None else delta.detach().clone()}


def _restore(state: dict, code, sim, delta) -> None:
    """Write a ``_state`` back into the optimised tensors (in place: Adam keeps its references)."""
    code.data.copy_(state["code"])
    for p, v in zip(sim.parameters(), state["sim"]):
        p.data.copy_(v)
    if delta is not None:
        delta.data.copy_(state["delta"])


def view_overlaps(prob: "Problem", code, sim, delta, views, chunk: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Silhouette intersection and union pixel counts [V], [V] of each of ``views`` rendered
    whole at ``image_side`` (``chunk`` views per render; the march's hits only)."""
    inter, union = [], []
    with torch.no_grad():
        wf = prob.field(code, sim)
        for c in torch.as_tensor(views, device=prob.dev).split(chunk):
            hit = prob.render(wf, prob.views(prob.cams, c, delta), silhouette=False, normals=False).hit.flatten(1)
            if prob.sure is not None:
                hit = hit & prob.sure[c].flatten(1)
            m = prob.masks[c].flatten(1)
            inter.append((hit & m).sum(1))
            union.append((hit | m).sum(1))
    return torch.cat(inter).double().cpu().numpy(), torch.cat(union).double().cpu().numpy()


def _val_views(prob: "Problem") -> np.ndarray:
    """``val_views`` views spread evenly over the sequence (the same ones every time)."""
    return spread(prob.cams.B, prob.cfg.optim.val_views)


def _val_iou(prob: "Problem", code, sim, delta) -> float:
    """Silhouette IoU over the ``val_views`` whole views at ``image_side``, pixels pooled."""
    inter, union = view_overlaps(prob, code, sim, delta, _val_views(prob))
    return float(inter.sum() / max(union.sum(), 1))


def _snapshot(prob: "Problem", code, sim, delta, it: int) -> dict | None:
    """The state at step ``it`` with its validation IoU (the same views each time); None
    without masks."""
    if prob.masks is None:
        return None
    return {"it": it, "val_iou": _val_iou(prob, code, sim, delta), **_state(code, sim, delta)}


def _save(workdir: Path, state: dict) -> None:
    """The new checkpoint, written whole before it replaces the last, which is kept as the
    one before: a file damaged later (a full disk, a copy cut short) still leaves one."""
    path, prev = workdir / CKPT, workdir / CKPT_PREV
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    if path.exists():
        path.replace(prev)
    tmp.replace(path)


def _load_checkpoint(workdir: Path, key: str, device) -> tuple[dict | None, list[str]]:
    """The newest readable checkpoint of this run's settings, or None (start over), and what
    the user should hear about damaged ones."""
    notes = []
    for rel in (CKPT, CKPT_PREV):
        path = workdir / rel
        if not path.exists():
            continue
        try:
            ckpt = torch.load(path, map_location=device, weights_only=False)
        except Exception as e:  # torch raises many kinds for a truncated or foreign file
            notes.append(f"optimize: {path} is damaged ({type(e).__name__}); not resumed from it")
            continue
        if isinstance(ckpt, dict) and ckpt.get("key") == key and ckpt.get("layout") == CKPT_LAYOUT:
            if notes:
                notes.append(f"optimize: resumed from {path} (step {ckpt['it']})")
            return ckpt, notes
        return None, notes  # other settings or an older layout: start over
    return None, notes


def _preview(prob: Problem, code, sim, workdir: Path, out: Path, view: int = 0) -> None:
    """One view at ``image_side``: the silhouette over the frame, beside the normal map."""
    with torch.no_grad():
        wf = prob.field(code, sim)
        o = prob.render(wf, prob.cams[[view]])
    H, W = prob.cams.size
    img = cv2.resize(backdrop(workdir, prob.names[view]), (W, H), interpolation=cv2.INTER_AREA)
    hit = o.hit[0].cpu().numpy()
    over = overlay(img, hit, None if prob.masks is None else prob.masks[view].cpu().numpy())
    nrm = ((o.normal[0].cpu().numpy() * 0.5 + 0.5) * 255 * hit[..., None]).astype(np.uint8)[..., ::-1]
    cv2.imwrite(str(out), np.concatenate([over, nrm], 1))


def start_candidates(codes: torch.Tensor, k: int, seed: int) -> list[int]:
    """Rows of the prior's training codes [N, L] that stand for k clusters of them (k-means,
    seeded): each cluster's code nearest its centre, in the order of the clusters."""
    from scipy.cluster.vq import kmeans2

    X = codes.double().cpu().numpy()
    if k >= len(X):
        return list(range(len(X)))
    centres, _ = kmeans2(X, k, seed=seed, minit="++")
    return list(dict.fromkeys(int(((X - c) ** 2).sum(1).argmin()) for c in centres))


def _val_photo(prob: "Problem", code, sim) -> tuple[float, int]:
    """The warp's loss over the ``val_views`` whole views at ``image_side`` (each with its
    partner), the views' mean, and the pixels the shape covers in them."""
    losses, hits = [], 0
    with torch.no_grad():
        for v in _val_views(prob):
            _, terms, _, out = prob.loss(code, sim, torch.tensor([int(v)], device=prob.dev))
            losses.append(float(terms["photo"]))
            hits += int(out.hit.sum())
    return float(np.mean(losses)), hits


def _start_code(cfg, prob: Problem, init: Fit, progress=None) -> tuple[torch.Tensor, dict | None]:
    """The code the fit starts from: the aligned mean code or, with ``start_candidates`` > 0
    and training codes in the prior, whichever of the mean code and that many training codes
    has the best silhouette IoU over the validation views at the aligned similarity (without
    masks: the lowest warp loss there). Where a fit ends depends on where it starts
    (docs/reconstruction.md: of three chairs two end better from the chosen training code, one
    worse; the warp alone on car 10008: "A start for the warp alone"). With ``start_trials``
    > 1 the best that many (and the mean code) are each fitted ``start_trial_steps`` steps
    first, and the lowest loss then wins (``_trial``)."""
    mean = init.code.to(prob.dev)
    k, codes = cfg.optim.start_candidates, prob.prior.codes
    if not k or codes is None or (prob.masks is None and not prob.use_photo) or cfg.optim.freeze_code:
        return mean, None
    rows = start_candidates(codes, k, cfg.seed)
    cands = [mean] + [codes[i].float() for i in rows]
    _, sim = _params(init.sim, mean)
    if prob.masks is not None:
        ious = [_val_iou(prob, c, sim, None) for c in cands]
        order = sorted(range(len(cands)), key=lambda i: -ious[i])  # stable: the first best leads
        info = {"training_rows": [None] + rows, "val_iou": ious}
    else:
        # The warp's loss is a mean over the pixels a shape covers, blind to how many: a
        # candidate covering under half the mean shape's pixels (the mean shape is what align
        # placed) is not eligible, or a sliver of surface could win.
        scored = [_val_photo(prob, c, sim) for c in cands]
        photo = [p for p, _ in scored]
        ok = [i for i, (_, n) in enumerate(scored) if i == 0 or n >= 0.5 * scored[0][1]]
        order = sorted(ok, key=lambda i: photo[i])
        info = {"training_rows": [None] + rows, "val_photo": photo, "val_pixels": [n for _, n in scored]}
    best = order[0]
    tried = order[:cfg.optim.start_trials]
    if len(tried) > 1:
        tried += [] if 0 in tried else [0]  # the mean code, align's own start, is always tried
        if progress:
            progress(0, cfg.optim.iters, f"fitting {len(tried)} start codes {cfg.optim.start_trial_steps} steps each")
        losses = [_trial(cfg, prob, init.sim, cands[i]) for i in tried]
        best = tried[int(np.argmin(losses))]
        info["trials"] = {"candidates": tried, "steps": cfg.optim.start_trial_steps, "loss": losses}
    info["chosen"] = best
    return cands[best].clone(), info


def _trial(cfg, prob: Problem, start: Similarity, code0: torch.Tensor) -> float:
    """The fit's own loss from ``code0`` at ``start``, the mean over the last half of
    ``start_trial_steps`` steps (the same seeded rays for every trial, apart from the fit's
    own stream), as tied headings are judged. Of four starts on ten table chairs the loss over
    steps 5-10 picked the best on 7, the IoU before any step on 4, the validation IoU after
    30-200 steps on 2-5 (docs/reconstruction.md, "Start trials")."""
    n = cfg.optim.start_trial_steps
    losses = _steps_from(cfg, prob, start, code0, np.random.default_rng(cfg.seed), n)
    return float(np.mean(losses[n // 2:]))


# Align scores its headings with the prior's mean shape in 8 small views; where the object
# is seen from one arc those can tie while the fit from the wrong one ends far worse
# (handheld chair 10001: 306.6 and 317.8 degrees at IoU 0.6239 / 0.6236; Chamfer x1000 from
# them 1.08-2.10 against 0.31-0.38; docs/reconstruction.md, "Tied headings"). The hypotheses
# within HEADING_TIE of the best, HEADING_APART from each other, are each fitted for
# HEADING_STEPS steps on the same rays, and the lowest loss over the last half of them wins:
# the fit's own loss tells them apart by then (0.0048 against 0.0030 after 10 steps there).
HEADING_TIE = 0.01  # of align's IoU (8 views at 64 px: 2.5x its 0.004 from the meshing alone)
HEADING_APART = 8.0  # degrees: nearer ones (the refinement's 2.8 and 5.6) are shoulders of one peak
HEADING_CANDIDATES = 3
HEADING_STEPS = 10


def heading_candidates(doc: dict) -> list[dict]:
    """Align's heading hypotheses (``init.json``'s ``hypotheses``: ``heading_deg``, ``iou``,
    ``R``, ``t``, ``scale``) that tie with its best, best first; [best] or [] when none do."""
    hyps = sorted(doc.get("hypotheses") or [], key=lambda h: -h["iou"])
    picked = hyps[:1]
    for h in hyps[1:]:
        if len(picked) == HEADING_CANDIDATES or h["iou"] < hyps[0]["iou"] - HEADING_TIE:
            break
        apart = [abs(h["heading_deg"] - p["heading_deg"]) % 360 for p in picked]
        if min(min(a, 360 - a) for a in apart) >= HEADING_APART:
            picked.append(h)
    return picked


def choose_heading(cfg, init: Fit, sees_masks: bool, probe, progress=None) -> tuple[Fit, dict | None]:
    """``init`` with the similarity of whichever tied heading fits best in a few steps;
    ``init`` itself, and None, when none tie or the fit sees no masks: the warp's loss alone
    barely tells headings apart (the video table's car 10001: 0.0503 against 0.0478 for the
    car turned round, which it preferred). ``probe(sim, rng)`` runs the fit's own HEADING_STEPS
    steps from the mean code at ``sim`` and returns their losses; each gets the same seeded
    rays, apart from the main fit's stream. Shared by DIST's fit and the Lin-style one, so the
    two start alike."""
    cands = heading_candidates(init.doc)
    if len(cands) < 2 or cfg.optim.freeze_sim or not sees_masks:
        return init, None
    if progress:
        progress(0, cfg.optim.iters, f"trying align's {len(cands)} tied headings")
    sims = [init.sim] + [Similarity.parse(h, "init.json") for h in cands[1:]]
    scores = [float(np.mean(probe(start, np.random.default_rng(cfg.seed))[HEADING_STEPS // 2:])) for start in sims]
    best = int(np.argmin(scores))
    info = {"headings_deg": [float(h["heading_deg"]) for h in cands], "align_iou": [float(h["iou"]) for h in cands],
            "loss": scores, "chosen": best}
    return Fit(init.code, sims[best], init.doc), info


def tied_start(init: Fit, headings: dict | None) -> Fit:
    """The start ``choose_heading`` chose (its ``headings`` record, as a checkpoint keeps it)."""
    if not headings or not headings["chosen"]:
        return init
    h = heading_candidates(init.doc)[headings["chosen"]]
    return Fit(init.code, Similarity.parse(h, "init.json"), init.doc)


def heading_summary(headings: dict | None) -> dict:
    """The stage summary's ``heading_deg`` and ``headings_tried`` where headings were tried."""
    if headings is None:
        return {}
    return {"heading_deg": headings["headings_deg"][headings["chosen"]],
            "headings_tried": len(headings["headings_deg"])}


def probe_steps(cfg, opt, step_loss, steps: int = HEADING_STEPS) -> list[float]:
    """``steps`` steps of ``opt`` on ``step_loss()`` (a fresh loss each call) under the fit's
    schedule; their losses (a ``probe`` for ``choose_heading``, a start's ``_trial``)."""
    losses = []
    for it in range(steps):
        _set_lr(cfg, opt, it)
        loss = step_loss()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


def _steps_from(cfg, prob: Problem, start: Similarity, code0: torch.Tensor, rng: np.random.Generator,
                steps: int = HEADING_STEPS) -> list[float]:
    """``steps`` steps of DIST's fit from ``code0`` at ``start`` on ``rng``'s rays, with a fresh
    optimiser; their losses (a tied heading's probe, a start's trial)."""
    code, sim = _params(start, code0, cfg)
    return probe_steps(cfg, _optimizer(cfg, code, sim), lambda: prob.loss(code, sim, *prob.sample(rng))[0], steps)


def _probe(cfg, prob: Problem, init: Fit):
    """DIST's ``probe`` for ``choose_heading``: HEADING_STEPS steps from the start code."""
    return lambda start, rng: _steps_from(cfg, prob, start, init.code.to(prob.dev), rng)


def _restarts(cfg, prob: Problem, init: Fit, rng: np.random.Generator, code0: torch.Tensor):
    """The start code plus random codes, a few steps each; the lowest final loss wins."""
    L = prob.prior.spec.code_size
    starts = [code0]
    if not cfg.optim.freeze_code:
        starts += [torch.tensor(rng.normal(0, cfg.optim.restart_sigma, L), dtype=torch.float32, device=prob.dev)
                   for _ in range(cfg.optim.restarts)]
    if len(starts) == 1:
        return starts[0], []
    scores = []
    for s in starts:
        code, sim = _params(init.sim, s, cfg)
        opt = _optimizer(cfg, code, sim)
        for _ in range(cfg.optim.restart_iters):
            loss, *_ = prob.loss(code, sim, *prob.sample(rng))
            opt.zero_grad()
            loss.backward()
            opt.step()
        scores.append(float(loss))
    return starts[int(np.argmin(scores))], scores


def _optimize(cfg, workdir: Path, key: str, progress) -> dict:
    out = workdir / "optim"
    (out / "previews").mkdir(parents=True, exist_ok=True)
    prob = Problem(cfg, workdir)
    init = read_init(workdir)
    if cfg.optim.freeze_code and not init.doc.get("given_code"):
        raise InputError(workdir / "init.json", "optim.freeze_code keeps a given code: align.source=given with an "
                                                "align.init_file holding 'sim3' and 'code'")
    ckpt, notes = _load_checkpoint(workdir, key, prob.dev)
    t0 = time.perf_counter()
    if ckpt is None:
        init, headings = choose_heading(cfg, init, prob.masks is not None, _probe(cfg, prob, init), progress)
        rng = np.random.default_rng(cfg.seed)
        start_code, start = _start_code(cfg, prob, init, progress)
        code0, restart_scores = _restarts(cfg, prob, init, rng, start_code)
        code, sim = _params(init.sim, code0, cfg)
        delta = _camera_delta(cfg, prob.cams.B, prob.dev)
        opt = _optimizer(cfg, code, sim, delta)
        start_it, rows, elapsed, best = 0, [], 0.0, _snapshot(prob, code, sim, delta, 0)
    else:
        code, sim = _params(init.sim, ckpt["state"]["code"], cfg)
        delta = _camera_delta(cfg, prob.cams.B, prob.dev)
        _restore(ckpt["state"], code, sim, delta)
        opt = _optimizer(cfg, code, sim, delta)
        opt.load_state_dict(ckpt["opt"])
        rng = np.random.default_rng()
        rng.bit_generator.state = ckpt["rng"]
        start_it, rows, elapsed, restart_scores = ckpt["it"], ckpt["rows"], ckpt["elapsed"], ckpt["restart_scores"]
        start, headings = ckpt["start"], ckpt.get("headings")
        best = ckpt["best"]
    for it in range(start_it, cfg.optim.iters):
        _set_lr(cfg, opt, it)
        loss, terms, iou, step = prob.loss(code, sim, *prob.sample(rng), delta=delta)
        opt.zero_grad()
        loss.backward()
        opt.step()
        # queries: the step's render (forward) field evaluations, exact on any machine
        rows.append({"iter": it, "loss": float(loss), **{k: float(v) for k, v in terms.items()}, "iou": round(iou, 4),
                     "scale": float(sim.scale), "queries": step.stats.queries,
                     "seconds": round(elapsed + time.perf_counter() - t0, 2)})
        if progress:
            progress(it + 1, cfg.optim.iters, f"loss {rows[-1]['loss']:.4f} IoU {rows[-1]['iou']:.3f}")
        if (it + 1) % cfg.optim.preview_every == 0 or it + 1 == cfg.optim.iters:
            _preview(prob, code, sim, workdir, out / "previews" / f"iter_{it + 1:04d}.png")
        last = it + 1 == cfg.optim.iters
        if (it + 1) % cfg.optim.val_every == 0 or last:
            now = _snapshot(prob, code, sim, delta, it + 1)
            if now is not None:
                rows[-1]["val_iou"] = now["val_iou"]
                if now["val_iou"] >= best["val_iou"]:
                    best = now
        if (it + 1) % cfg.optim.ckpt_every == 0 or last:
            _save(workdir, {"key": key, "layout": CKPT_LAYOUT, "it": it + 1, "state": _state(code, sim, delta),
                              "best": best, "opt": opt.state_dict(), "rng": rng.bit_generator.state, "rows": rows,
                              "restart_scores": restart_scores, "start": start, "headings": headings,
                              "elapsed": elapsed + time.perf_counter() - t0})
    write_fit_log(workdir, rows)
    last_iou = rows[-1].get("val_iou") if rows else None
    kept = cfg.optim.iters
    if (cfg.optim.keep_best and best is not None and last_iou is not None
            and best["val_iou"] > last_iou + cfg.optim.keep_best_margin):
        _restore(best, code, sim, delta)  # the fit ran away from the masks: keep the best state
        kept = best["it"]
        if kept == 0:  # a silent fallback to the start would read as a result: say it
            notes.append(f"optimize: the fit never beat its start on the validation views (IoU {best['val_iou']:.3f} at the "
                         f"start, {last_iou:.3f} at the end): the mesh is the start shape; look at the masks "
                         f"(observe/) and the overlays before trusting it")
    with torch.no_grad():
        if prob.masks is not None:
            inter, union = view_overlaps(prob, code, sim, delta, range(prob.cams.B))
            final_iou = float(np.mean(inter / np.maximum(union, 1)))  # the mean of the views' IoUs
        else:
            final_iou = None
    result = {"iters": cfg.optim.iters, "final_loss": rows[-1]["loss"] if rows else None,
              "mean_iou_all_views": None if final_iou is None else float(final_iou),
              "used_depth": prob.use_depth, "restart_losses": restart_scores, "start": start, "headings": headings,
              "kept_iter": kept, "last_val_iou": last_iou,
              "kept_val_iou": last_iou if kept == cfg.optim.iters else best["val_iou"]}
    if delta is not None:
        result["camera_updates"] = {"names": prob.names, "delta": delta.detach().tolist(),
                                    "max_rotation_deg": float(delta[:, :3].norm(dim=1).max().rad2deg()),
                                    "max_translation": float(delta[:, 3:].norm(dim=1).max())}
        moved = prob.full_cams.updated(delta.detach()).to("cpu", torch.float64)
        write_cameras(workdir / REFINED_CAMERAS, dc.Camera(prob.posed_K, moved.R, moved.t, moved.size),
                      prob.names, source=f"{prob.poses_source}+refined")
    else:
        (workdir / REFINED_CAMERAS).unlink(missing_ok=True)  # from an earlier run with refine_cameras
    write_result(workdir, code, Similarity.of(sim), **result)
    return {"iters": cfg.optim.iters, "final_loss": result["final_loss"], "mean_iou": result["mean_iou_all_views"],
            "used_depth": prob.use_depth, "photo_weight": prob.w_photo, "warnings": notes,
            "earlier_seconds": round(elapsed, 2), **heading_summary(headings)}  # elapsed: before a resume


def run(cfg, workdir: Path, progress=None) -> StageResult:
    """``method=deepsdf``: the point fit of ``deepsdf.py`` instead; ``method=lin``: the
    photometric mesh fit of ``lin.py``. Reads ``cameras.json``,
    ``observe/``, ``init.json`` and (photometric term, previews) ``frames/``; writes ``optim/ckpt.pt`` (resumable), ``optim/log.csv`` (one row a step),
    ``optim/previews/``, ``optim/result.json`` (the code, ``sim3`` and the fit's figures) and,
    with ``refine_cameras``, ``optim/cameras.json``."""
    workdir = Path(workdir)
    if cfg.method == "deepsdf":  # the sparse-depth baseline (pipeline/stages/deepsdf.py)
        key = settings_hash("deepsdf", cfg.deepsdf, cfg.prior_ref, cfg.seed, input_text(workdir, "init.json", "align"))
        return cached(workdir, NAME, key, ["optim/result.json"], lambda: deepsdf.fit(cfg, workdir, progress))
    if cfg.method == "lin":  # the video baseline (pipeline/stages/lin.py)
        key = settings_hash("lin", cfg.lin, cfg.optim, cfg.prior_ref, cfg.seed, input_text(workdir, "init.json", "align"))
        return cached(workdir, NAME, key, ["optim/result.json"], lambda: lin.fit(cfg, workdir, key, progress))
    key = settings_hash(cfg.optim, cfg.prior_ref, cfg.seed, input_text(workdir, "init.json", "align"))
    return cached(workdir, NAME, key, ["optim/result.json"], lambda: _optimize(cfg, workdir, key, progress))
