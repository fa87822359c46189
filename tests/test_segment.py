"""Masks estimated from posed frames: the geometry helpers against closed forms, the estimate
against the simulator's true masks, and observe choosing given / estimated / no masks."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import dist_core as dc
from pipeline import segment
from pipeline.config import compose as recon_compose
from pipeline.errors import InputError
from pipeline.formats import read_cameras, read_mask, read_unsure
from pipeline.sim.config import compose
from pipeline.sim.runner import run
from pipeline.stages import ingest, observe, poses


def test_look_at_point_and_ball_footprint():
    rng = np.random.default_rng(1)
    target = np.array([0.3, -0.2, 1.0])
    eyes = target + rng.normal(size=(6, 3)) * 3
    cams = dc.Camera.look_at(eyes, target, [0.0, -1.0, 0.0], [100.0, 100.0, 40.0, 30.0], (60, 80),
                             dtype=torch.float64)
    R, t = cams.R.numpy(), cams.t.numpy()
    C = -np.einsum("nji,nj->ni", R, t)
    assert np.allclose(segment.look_at_point(R, C), target, atol=1e-9)
    # The footprint of a ball is the set of pixels whose ray passes within its radius.
    foot = segment.ball_footprint(cams.K[0].numpy(), R[0], t[0], target, 0.5, (60, 80))
    d = np.linalg.norm(C[0] - target)
    r_px = 100.0 * 0.5 / np.sqrt(d ** 2 - 0.25)  # tangent cone's half-angle, at the image centre
    v, u = np.mgrid[0:60, 0:80] + 0.5
    far = np.hypot(u - 40, v - 30)
    assert foot[far < r_px - 1.5].all() and not foot[far > r_px + 1.5].any()


def _orbit_of_a_ball(n=16, size=(90, 120)):
    """Cameras on a ring around a ball (centre 0, radius 0.5) and its exact masks [n, H, W]."""
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    eyes = np.c_[2.5 * np.sin(ang), np.full(n, -0.6), 2.5 * np.cos(ang)]
    cams = dc.Camera.look_at(eyes, np.zeros(3), [0.0, -1.0, 0.0], [150.0, 150.0, 60.0, 45.0], size,
                             dtype=torch.float64)
    K, R, t = cams.K.numpy(), cams.R.numpy(), cams.t.numpy()
    truth = np.stack([segment.ball_footprint(K[i], R[i], t[i], np.zeros(3), 0.5, size) for i in range(n)])
    return K, R, t, truth


def test_vote_hull_holds_what_most_views_hold():
    """True masks: every voxel inside the ball is held by all views that see it, and none far
    outside it is. A strip of background added to one view's mask moves no voxel's share by
    more than one view's vote (a voxel counts only where at least half the views see it)."""
    K, R, t, truth = _orbit_of_a_ball()
    X, share, step = segment.vote_hull(truth, K, R, t, np.zeros(3), 1.0, None, 0.5)
    r = np.linalg.norm(X, axis=1)
    assert 0.005 < step < 0.05 and (share[r < 0.5 - 2 * step] == 1).all()
    assert (share[r > 0.8] < 1).all()
    bad = truth.copy()
    bad[0, :, :15] = True  # a strip of background in one view
    share_bad = segment.view_votes(X, bad, K, R, t, len(bad) // 2)
    assert 0 < np.abs(share_bad - share).max() <= 1 / 8 + 1e-9


def test_refine_masks_restores_a_lost_part_and_drops_a_stray_one():
    """A red textured ball on green noise; one view's mask lost its lower half, another's holds
    a patch of background. The refinement, from the other views' votes, gives back both views
    at IoU >= 0.95 against the exact footprint, and leaves the good views as good."""
    K, R, t, truth = _orbit_of_a_ball()
    rng = np.random.default_rng(0)
    n, H, W = truth.shape
    frames = np.where(truth[..., None], [40, 40, 200], [60, 170, 60]) + rng.normal(0, 12, (n, H, W, 3))
    frames = np.clip(frames, 0, 255).astype(np.uint8)
    masks = truth.copy()
    masks[0, 45:] = False
    masks[3, 5:25, 5:25] = True
    cfg = segment.SegmentConfig()
    no_labels = np.zeros((n, 2, H, W), bool)  # no stereo: the votes and the colours alone
    out = segment.refine_masks(frames, masks, no_labels, K, R, t, np.zeros(3), 1.0, None, cfg)
    iou = [(a & b).sum() / (a | b).sum() for a, b in zip(out, truth)]
    before = [(a & b).sum() / (a | b).sum() for a, b in zip(masks, truth)]
    assert before[0] < 0.7 and before[3] < 0.9
    assert min(iou) >= 0.95, iou
    # GrabCut's k-means start is seeded: the same input gives the same masks.
    cv2.randu(np.zeros(8), 0, 1)  # move OpenCV's global generator on
    assert (segment.refine_masks(frames, masks, no_labels, K, R, t, np.zeros(3), 1.0, None, cfg) == out).all()


def test_hull_agreement_falls_as_the_views_disagree():
    """A ball's exact masks agree with their vote hull; masks that lost the lower half in
    every third view, then in every second one, agree less and less (the hull keeps what most
    views hold, and the views that lost it no longer match its footprint)."""
    K, R, t, truth = _orbit_of_a_ball()

    def agreement(masks):
        X, share, step = segment.vote_hull(masks, K, R, t, np.zeros(3), 1.0, None, 0.6)
        return segment.hull_agreement(masks, K, R, t, X[share >= 0.6], step)

    third, half = truth.copy(), truth.copy()
    third[::3, 45:] = False
    half[::2, 45:] = False
    a, b, c = agreement(truth), agreement(third), agreement(half)
    assert 0.6 < a <= 1 and a - b > 0.03 and b - c > 0.03, (a, b, c)
    assert segment.hull_agreement(truth, K, R, t, np.zeros((0, 3)), 0.01) == 0.0


def _ray_distances(K, R, t, size, axis_point, lo, hi, n=400):
    """For every pixel [N, H, W]: the least distance from the vertical line x = axis_point
    (world y down) of the ray's points with y in [lo, hi] (inf where the ray has none)."""
    H, W = size
    v, u = np.mgrid[0:H, 0:W] + 0.5
    out = []
    for k, r, tt in zip(K, R, t):
        d_cam = np.stack([(u - k[2]) / k[0], (v - k[3]) / k[1], np.ones_like(u)], -1)
        d = d_cam @ r  # world directions (R^T d_cam, row-wise)
        o = -r.T @ tt
        s = np.linspace(0, 6, n)
        p = o + s[:, None, None, None] * d  # [n, H, W, 3]
        dist = np.hypot(p[..., 0] - axis_point[0], p[..., 2] - axis_point[2])
        inside = (p[..., 1] >= lo) & (p[..., 1] <= hi)
        out.append(np.where(inside, dist, np.inf).min(0))
    return np.stack(out)


def test_contact_gap_is_the_column_between_the_hull_and_the_ground():
    """A ball (radius 0.5) whose masks lost what held it up: with the ground 0.4 below it the
    unsure pixels are those seeing the column under the ball's lowest tenth (a disc of radius
    0.3 at its bottom cap) down to the ground; the ground at the ball's foot gives none."""
    K, R, t, truth = _orbit_of_a_ball()
    cfg = segment.SegmentConfig()
    up = np.array([0.0, -1.0, 0.0])  # y down
    gap = segment.contact_gap(truth, K, R, t, np.zeros(3), 1.0, (up, -0.9), cfg)
    near = _ray_distances(K, R, t, truth.shape[1:], np.zeros(3), 0.55, 0.85)
    far = _ray_distances(K, R, t, truth.shape[1:], np.zeros(3), 0.45, 0.95)
    inside, outside = (near < 0.22) & ~truth, far > 0.42
    assert inside.sum() > 500
    assert gap[inside].mean() > 0.97 and not gap[outside].any() and not (gap & truth).any()
    assert not segment.contact_gap(truth, K, R, t, np.zeros(3), 1.0, (up, -0.5), cfg).any()
    assert not segment.contact_gap(truth, K, R, t, np.zeros(3), 1.0, (up, -1.2), cfg).any()  # 0.7: on a stand
    assert not segment.contact_gap(truth, K, R, t, np.zeros(3), 1.0, None, cfg).any()


def _ball_on_two_legs():
    """16 views round a ball on two legs (world y down, the ground at y = 0.9) whose masks
    lost the legs' lower parts at different heights: (K, R, t, size, target, grid points
    [G, 3], the kept part [G] bool, the whole [G] bool, the legs [(x, lowest y kept)])."""
    n, size = 16, (120, 120)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    target = np.array([0.0, 0.3, 0.0])
    eyes = target + np.c_[3.0 * np.sin(ang), np.full(n, -1.0), 3.0 * np.cos(ang)]
    cams = dc.Camera.look_at(eyes, target, [0.0, -1.0, 0.0], [130.0, 130.0, 60.0, 60.0], size,
                             dtype=torch.float64)
    K, R, t = cams.K.numpy(), cams.R.numpy(), cams.t.numpy()
    g = np.mgrid[-0.5:0.5:0.01, -0.5:0.95:0.01, -0.5:0.5:0.01].reshape(3, -1).T
    ball = np.linalg.norm(g - [0, -0.1, 0], axis=1) < 0.35
    legs = [(x, end) for x, end in ((-0.2, 0.5), (0.2, 0.7))]  # (x, the lowest y its mask keeps)
    on = lambda x: np.hypot(g[:, 0] - x, g[:, 2]) < 0.05  # noqa: E731
    whole = ball | (on(-0.2) | on(0.2)) & (g[:, 1] > 0.1) & (g[:, 1] < 0.9)
    kept = ball | np.any([on(x) & (g[:, 1] > 0.1) & (g[:, 1] < end) for x, end in legs], 0)
    return K, R, t, size, target, g, kept, whole, legs


def test_contact_gap_gives_each_lost_leg_its_own_column():
    """A ball on two legs whose masks lost the legs' lower parts at different heights (one
    0.4 above the ground, the other 0.2): each leg's lost part, seen between the ground and
    where its mask ends, is unsure, and nothing away from the legs is. (A gap under the
    hull's lowest part alone covered the second leg's end and missed the first.)"""
    K, R, t, size, target, g, kept, whole, legs = _ball_on_two_legs()
    masks = np.stack([segment.hull_footprint(g[kept], K[i], R[i], t[i], size, 0.01) for i in range(len(K))])
    truth = np.stack([segment.hull_footprint(g[whole], K[i], R[i], t[i], size, 0.01) for i in range(len(K))])
    cfg = segment.SegmentConfig()
    gap = segment.contact_gap(masks, K, R, t, target, 1.0, (np.array([0.0, -1.0, 0.0]), -0.9), cfg)
    assert not (gap & masks).any()
    for x, end in legs:
        near = _ray_distances(K, R, t, size, np.array([x, 0, 0]), end + 0.03, 0.87) < 0.03
        lost = near & truth & ~masks
        assert lost.sum() > 100 and gap[lost].mean() > 0.95, (x, gap[lost].mean())
    away = np.minimum(*[_ray_distances(K, R, t, size, np.array([x, 0, 0]), 0.2, 0.95) for x, _ in legs]) > 0.2
    assert not gap[away].any()


def test_contact_gap_has_no_column_under_a_part_only_some_masks_hold():
    """A blob beside the legs that three views in four hold (a stray patch of their masks: in
    the loose hull, not the tight one) begins over nothing, like a lost leg's end, but nothing
    every view holds stands over it: no column under it (handheld table 10002 had one, and
    align's carve grew into it), while the legs keep theirs."""
    K, R, t, size, target, g, kept, whole, legs = _ball_on_two_legs()
    blob = (np.hypot(g[:, 0], g[:, 2] - 0.45) < 0.05) & (g[:, 1] > 0.5) & (g[:, 1] < 0.6)
    masks = np.stack([segment.hull_footprint(g[kept | blob] if i % 4 else g[kept], K[i], R[i], t[i], size, 0.01)
                      for i in range(len(K))])
    truth = np.stack([segment.hull_footprint(g[whole], K[i], R[i], t[i], size, 0.01) for i in range(len(K))])
    cfg = segment.SegmentConfig()
    X, share, _ = hull = segment.vote_hull(masks, K, R, t, target, 1.0, (np.array([0.0, -1.0, 0.0]), -0.9),
                                           cfg.hull_keep)
    near_blob = np.linalg.norm(X - [0, 0.55, 0.45], axis=1) < 0.04
    assert near_blob.any() and (share[near_blob] >= cfg.hull_keep).all() and (share[near_blob] < cfg.hull_sure).all()
    gap = segment.contact_gap(masks, K, R, t, target, 1.0, (np.array([0.0, -1.0, 0.0]), -0.9), cfg, hull)
    under = _ray_distances(K, R, t, size, np.array([0, 0, 0.45]), 0.62, 0.88) < 0.04
    legs_seen = np.minimum(*[_ray_distances(K, R, t, size, np.array([x, 0, 0]), 0.2, 0.95) for x, _ in legs]) < 0.15
    under &= ~masks & ~legs_seen
    assert under.sum() > 100 and not gap[under].any(), gap[under].mean()
    for x, end in legs:
        lost = (_ray_distances(K, R, t, size, np.array([x, 0, 0]), end + 0.03, 0.87) < 0.03) & truth & ~masks
        assert lost.sum() > 100 and gap[lost].mean() > 0.95, (x, gap[lost].mean())


def test_contact_gap_has_no_column_under_a_shelf_between_lost_legs():
    """A ball on two legs with a shelf between them (0.26 above the ground, in the hull's
    lowest tenth), the legs lost below 0.2, seen from low cameras that see under the shelf:
    each leg keeps its column, and the ground under the shelf, background from every side, is
    not unsure. (A column under the hull's lowest tenth as a whole covered it all; on
    pmo_ground chair 10003 it spanned the stretchers, and the fit laid a bar on the ground.)"""
    n, size = 16, (120, 120)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    target = np.array([0.0, 0.3, 0.0])
    eyes = target + np.c_[3.0 * np.sin(ang), np.full(n, 0.45), 3.0 * np.cos(ang)]  # 0.15 above the ground
    cams = dc.Camera.look_at(eyes, target, [0.0, -1.0, 0.0], [130.0, 130.0, 60.0, 60.0], size,
                             dtype=torch.float64)
    K, R, t = cams.K.numpy(), cams.R.numpy(), cams.t.numpy()
    g = np.mgrid[-0.5:0.5:0.01, -0.5:0.95:0.01, -0.5:0.5:0.01].reshape(3, -1).T
    ball = np.linalg.norm(g - [0, -0.1, 0], axis=1) < 0.35
    shelf = (np.abs(g[:, 0]) < 0.3) & (np.abs(g[:, 2]) < 0.15) & (g[:, 1] > 0.62) & (g[:, 1] < 0.64)
    legs = ((np.hypot(g[:, 0] + 0.3, g[:, 2]) < 0.05) | (np.hypot(g[:, 0] - 0.3, g[:, 2]) < 0.05)) & (g[:, 1] > 0.05)
    kept, whole = ball | shelf | legs & (g[:, 1] < 0.7), ball | shelf | legs & (g[:, 1] < 0.9)
    masks = np.stack([segment.hull_footprint(g[kept], K[i], R[i], t[i], size, 0.01) for i in range(n)])
    truth = np.stack([segment.hull_footprint(g[whole], K[i], R[i], t[i], size, 0.01) for i in range(n)])
    gap = segment.contact_gap(masks, K, R, t, target, 1.0, (np.array([0.0, -1.0, 0.0]), -0.9), segment.SegmentConfig())
    near_legs = [_ray_distances(K, R, t, size, np.array([x, 0, 0]), 0.2, 0.95) for x in (-0.3, 0.3)]
    for x, near in zip((-0.3, 0.3), near_legs):
        lost = (_ray_distances(K, R, t, size, np.array([x, 0, 0]), 0.73, 0.87) < 0.03) & truth & ~masks
        assert lost.sum() > 100 and gap[lost].mean() > 0.95, (x, gap[lost].mean())
    under = (_ray_distances(K, R, t, size, np.zeros(3), 0.7, 0.88) < 0.04) & ~masks & (np.minimum(*near_legs) > 0.15)
    assert under.sum() > 100 and not gap[under].any(), (under.sum(), gap[under].mean())


def test_ground_plane_from_points():
    rng = np.random.default_rng(0)
    up = np.array([0.0, -1.0, 0.0])  # OpenCV world: y down
    ground = np.c_[rng.uniform(-2, 2, 600), np.full(600, 0.5), rng.uniform(-2, 2, 600)]
    ground += rng.normal(scale=0.003, size=ground.shape)
    obj = rng.normal(scale=0.2, size=(300, 3)) + [0, 0, 0]
    n, d = segment.ground_plane(np.r_[ground, obj], up, np.zeros(3), 4.0, rng)
    assert np.allclose(n, up, atol=0.01) and abs(d + 0.5) < 0.01
    assert segment.ground_plane(obj, up, np.zeros(3), 4.0, rng) is None  # no plane holds a fifth


def test_mask_source():
    cfg = recon_compose("recon", ["input=x", "workdir=y"])
    assert observe.mask_source(cfg, True, True, 8) == "given"
    assert observe.mask_source(cfg, False, True, 8) == "estimate"
    assert observe.mask_source(cfg, False, False, 8) is None  # depth alone: nothing to segment
    assert observe.mask_source(cfg, False, True, 1) is None
    cfg.observe.masks = "estimate"
    assert observe.mask_source(cfg, True, True, 8) == "estimate"
    with pytest.raises(InputError, match="needs colour frames and at least 2 posed views"):
        observe.mask_source(cfg, False, False, 8)
    cfg.observe.masks = "given"
    assert observe.mask_source(cfg, False, True, 8) is None


@pytest.fixture(scope="module")
def chair(tmp_path_factory):
    scene = tmp_path_factory.mktemp("seg") / "chair"
    run(compose([f"out={scene}", "scene=handheld", "shape.category=chair", "shape.seed=0", "shape.resolution=96",
                 "scene.cameras=given", "scene.trajectory.frames=12"]))
    return scene


def test_estimated_masks_match_the_true_ones(chair, tmp_path):
    """Given cameras (no SfM points: the ground comes from stereo points), no masks/: observe
    estimates them; against the simulator's masks the mean IoU is at least 0.85."""
    src = tmp_path / "nomask"
    shutil.copytree(chair, src)
    shutil.rmtree(src / "masks")
    wd = tmp_path / "w"
    cfg = recon_compose("recon", [f"input={src}", f"workdir={wd}"])
    for stage in (ingest, poses):
        stage.run(cfg, wd)
    res = observe.run(cfg, wd)
    assert res.summary["masks_source"] == "estimated" and res.summary["ground_plane"]
    masks, _ = observe.observations(wd)
    names = read_cameras(wd / "cameras.json").names
    truth = np.stack([read_mask(chair / "masks" / f"{n}.png") > 0 for n in names])
    iou = [(a & b).sum() / (a | b).sum() for a, b in zip(masks, truth)]
    assert np.mean(iou) >= 0.85, iou
    assert len(list((wd / "observe" / "masks_estimated").glob("*.png"))) == len(names)
    assert cv2.imread(str(wd / "observe" / "masks_estimated.png")) is not None
    unsure = read_unsure(wd)  # the gap to the ground: background by the masks, not object
    assert unsure.shape == masks.shape and not (unsure & masks).any()
    assert res.summary["unsure_fraction"] == round(float(unsure.mean()), 4)
    assert 0.3 < res.summary["hull_agreement"] <= 1  # what optimize's warp weight reads
    # A rerun keeps them; given masks, when they appear, replace them (and no pixel is unsure).
    assert not observe.run(cfg, wd).ran
    shutil.copytree(chair / "masks", src / "masks")
    res = observe.run(cfg, wd)
    assert res.ran and "masks_source" not in res.summary
    assert (observe.observations(wd)[0] == truth).all() and read_unsure(wd) is None
    # The estimator's settings do not touch given masks: still cached.
    other = recon_compose("recon", [f"input={src}", f"workdir={wd}", "observe.segment.window=9"])
    assert not observe.run(other, wd).ran
    assert json.loads((wd / "observe.done.json").read_text())
