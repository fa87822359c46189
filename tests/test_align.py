"""Alignment and optimisation helpers against independent truth: the up direction of level
cameras in a rotated world, the per-heading normalisation of a box, the outline band, and the
sampled-pixel render against the whole-image render it must reproduce."""
import math

import numpy as np
import torch
from scipy.spatial.transform import Rotation

import dist_core as dc
from dist_core import analytic as A
from pipeline.stages.align import _normalisation, azimuth_gap, up_direction, visual_hull
from pipeline.stages.optimize import outline_band, pixel_uv, ray_weights

Q = Rotation.from_rotvec([1.2, -2.0, 0.7]).as_matrix()  # an arbitrary world frame (139 degrees)


def _level_cameras(az_deg, elev_deg, Q=np.eye(3), roll_deg=None):
    """Cameras on a path around the origin with y-up level x axes, then expressed in world Q."""
    eyes, rng = [], np.random.default_rng(0)
    for a, e in zip(np.radians(az_deg), np.radians(elev_deg)):
        r = 2.3 + 0.2 * rng.standard_normal()
        eyes.append([r * math.cos(e) * math.sin(a), r * math.sin(e), r * math.cos(e) * math.cos(a)])
    cams = dc.Camera.look_at(eyes, [0.1, 0.0, -0.05], [0, 1, 0], (100.0, 100.0, 40.0, 30.0), (60, 80), dtype=torch.float64)
    R = cams.R.numpy() @ Q.T  # world x' = Q x: R' = R Q^T, centres move with Q
    if roll_deg is not None:
        R = np.stack([Rotation.from_rotvec([0, 0, math.radians(r)]).as_matrix() @ Ri for r, Ri in zip(roll_deg, R)])
    C = cams.centers.numpy() @ Q.T
    t = -np.einsum("bij,bj->bi", R, C)
    return dc.Camera(cams.K, torch.tensor(R), torch.tensor(t), cams.size)


def test_up_is_perpendicular_to_level_camera_x_axes_in_any_world_frame():
    # A short handheld-like arc (the trajectory-plane fit was 24 degrees off on such a path).
    az = np.linspace(-70, 70, 8)
    elev = 32 + 4 * np.sin(np.linspace(0, 3, 8))
    for world in (np.eye(3), Q):
        up = up_direction(_level_cameras(az, elev, world))
        assert np.degrees(np.arccos(np.clip(up @ (world @ [0, 1, 0]), -1, 1))) < 1e-6
    # A few degrees of roll per frame tilt it by about as much, not more.
    roll = np.random.default_rng(1).normal(0, 2.0, len(az))
    up = up_direction(_level_cameras(az, elev, Q, roll))
    assert np.degrees(np.arccos(up @ (Q @ [0, 1, 0]))) < 3.0


def test_up_falls_back_to_the_camera_up_when_the_cameras_never_turn():
    cams = _level_cameras(np.zeros(5), np.full(5, 20.0))
    up = up_direction(cams)
    cam_up = -cams.R.numpy()[:, 1, :].mean(0)
    assert np.allclose(up, cam_up / np.linalg.norm(cam_up))


def test_normalisation_centres_the_box_in_the_hypothesis_axes():
    """A box rotated by R in the world: its hull points, normalised in R's axes, give the box's
    centre and the bounding sphere of its corners (DeepSDF's normalisation) whatever R is."""
    half, centre = np.array([0.4, 0.7, 0.2]), np.array([0.3, -1.0, 2.0])
    g = np.stack(np.meshgrid(*[np.linspace(-h, h, 21) for h in half], indexing="ij"), -1).reshape(-1, 3)
    voxel = 2 * half / 20
    for R in (np.eye(3), Q, Rotation.from_rotvec([0, 0.6, 0]).as_matrix()):
        pts = g @ R.T + centre
        c, scale = _normalisation(pts, voxel @ R.T, R)
        assert np.allclose(c, centre, atol=1e-9)
        radius = np.linalg.norm(half) + np.linalg.norm(voxel) / 2
        assert abs(scale - 1.03 * radius) < 1e-9


def test_outline_band_holds_the_pixels_next_to_the_other_value():
    m = np.zeros((1, 60, 80), np.float32)
    m[0, 20:40, 25:60] = 1
    band = outline_band(m, frac=1 / 80)  # k = 1 px
    inb = np.zeros(60 * 80, bool)
    inb[band[0]] = True
    inb = inb.reshape(60, 80)
    b = m[0] > 0.5
    pad = np.pad(b, 1, mode="edge")
    neigh = np.zeros_like(b)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            neigh |= pad[1 + dy:61 + dy, 1 + dx:81 + dx] != b
    assert np.array_equal(inb, neigh)


def test_ray_weights_make_the_sampled_mean_the_frame_mean():
    """Rays drawn as the fit draws them (uniform, a band, depth pixels): the weights are the
    inverse of the mixture's density (which sums to one over the frame), and the weighted mean
    of a per-pixel value over many draws is its mean over the whole frame, where the plain
    mean over the draws is not."""
    rng = np.random.default_rng(0)
    n = 60 * 80
    band, dp = np.arange(1000, 1400), rng.choice(n, 300, replace=False)
    parts = [(1024, None), (1024, band), (512, dp)]
    w_all = ray_weights(np.arange(n), n, parts)
    assert abs((1 / w_all).sum() / n - 1) < 1e-12
    value = rng.random(n) + 5 * np.isin(np.arange(n), band)  # costs concentrated in the band
    draws = [np.concatenate([rng.integers(0, n, 1024), band[rng.integers(0, len(band), 1024)],
                             dp[rng.integers(0, len(dp), 512)]]) for _ in range(400)]
    weighted = np.mean([(ray_weights(p, n, parts) * value[p]).mean() for p in draws])
    plain = np.mean([value[p].mean() for p in draws])
    assert abs(weighted / value.mean() - 1) < 0.01 and plain > 2 * value.mean()


def test_sampled_pixels_render_as_in_the_whole_image():
    """pixel_uv's centres reproduce the whole-image render at those pixels (index convention)."""
    cams = dc.Camera.look_at([[0.3, 0.4, 2.5]], [0, 0, 0], [0, 1, 0], (70.0, 70.0, 40.0, 30.0), (60, 80))
    field = A.Box((0.5, 0.3, 0.4))
    cfg = dc.TracerConfig.preset("dist")
    with torch.no_grad():
        full = dc.render(field, cams, cfg, normals=False)
        pix = torch.randint(0, 60 * 80, (1, 500), generator=torch.Generator().manual_seed(0))
        part = dc.render(field, cams, cfg, uv=pixel_uv(pix, 80).float(), normals=False)
    assert 50 < int(part.hit.sum()) < 450
    assert torch.equal(part.hit, full.hit.flatten(1)[0, pix])
    both = part.hit
    assert torch.allclose(part.depth[both], full.depth.flatten(1)[0, pix][both], atol=1e-4)


def test_mesh_silhouettes_match_the_closed_form_ones_under_a_similarity():
    """The heading search's silhouettes (a marching-cubes mesh ray cast through a
    similarity's canonical frame) against the closed-form silhouettes of the same analytic
    shape seen by the equivalent canonical cameras (x_cam = s R_w R x_c + R_w t + t_w, the
    same image as x_cam / s). Smooth spheres, placed so that no rotation maps the shape to
    itself: on a box chair the grid bevels every edge (IoU 0.92 at 60 px, legs 2 px wide)."""
    from pipeline.stages.lin import Raycaster
    from pipeline.stages.views import mesh_silhouettes

    from helpers import truth

    field = A.Union(A.Sphere(0.45, (0.1, 0.0, 0.0)), A.Sphere(0.25, (-0.35, 0.35, 0.2)),
                    A.Sphere(0.15, (0.0, -0.3, -0.5)))
    caster = Raycaster(*dc.marching_cubes(field, resolution=96))
    s, R = 2.7, Rotation.from_euler("xyz", [10, 70, -5], degrees=True).as_matrix()
    t = np.array([0.4, -1.2, 3.0])
    centre = torch.tensor(t)
    eyes = t + 6.0 * np.array([[0, 0.3, 1], [1, 0.5, 0], [-0.7, 0.2, -0.7]])
    world = dc.Camera.look_at(eyes, centre.tolist(), [0, 1, 0], (80.0, 80.0, 40.0, 30.0), (60, 80),
                              dtype=torch.float64)
    got = mesh_silhouettes(caster, world, s, R, t)
    canon = dc.Camera(world.K, world.R @ torch.tensor(R), (world.R @ centre + world.t) / s, world.size)
    want = torch.isfinite(truth(field, canon)[0]).numpy()
    assert want.sum() > 1000
    assert dc.iou(got, want) > 0.995  # 0.9986: a few boundary pixels of the 96^3 facets
    # Another similarity (1 / s, R^T, -t): the object is not where the rays look for it.
    assert dc.iou(mesh_silhouettes(caster, world, 1 / s, R.T, -t), want) < 0.5


def test_the_hull_of_an_object_seen_from_one_side_is_carved_by_views_it_lies_outside():
    # A ball seen from an arc of 140 degrees, tightly framed, every mask inside its frame
    # (closed form): the space behind the ball lies outside the frames of the views at the
    # arc's ends, which must still carve it (the whole object is in their frames). The hull's
    # extent along each axis is then near the ball's diameter (1.78 x 1.11 x 1.55 when views
    # only carve what is in their frames).
    ball = A.Sphere(0.5)
    az = np.radians(np.linspace(-70, 70, 15))
    eyes = [[3 * math.sin(a), 1.0, 3 * math.cos(a)] for a in az]
    cams = dc.Camera.look_at(eyes, [0, 0, 0], [0, 1, 0], (300.0, 300.0, 60.0, 60.0), (120, 120), dtype=torch.float64)
    o, d, _ = cams.rays()
    masks = torch.isfinite(ball.intersect(o.reshape(-1, 3), d.reshape(-1, 3))).reshape(cams.B, 120, 120).numpy()
    assert not (masks[:, 0].any() or masks[:, -1].any() or masks[:, :, 0].any() or masks[:, :, -1].any())
    hull, voxel = visual_hull(cams, masks, 48)
    extent = hull.max(0) - hull.min(0) + voxel
    assert (extent < 1.3).all(), extent
    assert (extent > 0.95).all(), extent  # and the ball itself is kept
    # Frames panned away from the object (empty masks) carve nothing outside their frames.
    away = dc.Camera.look_at([[3.0, 1.0, 0.0]] * 3, [[6.0, 1.0, 0.0]] * 3, [0, 1, 0], (300.0, 300.0, 60.0, 60.0),
                             (120, 120), dtype=torch.float64)
    both = dc.Camera(torch.cat([cams.K, away.K]), torch.cat([cams.R, away.R]), torch.cat([cams.t, away.t]), cams.size)
    hull2, _ = visual_hull(both, np.concatenate([masks, np.zeros((3, 120, 120), bool)]), 48)
    assert len(hull2) > 0.8 * len(hull)


def test_a_dilated_carve_keeps_legs_thinner_than_its_voxels():
    """A tall table on legs 1.2 pixels wide in its frames, from a full orbit (closed-form masks):
    voxel centres rarely project onto such a leg in 90% of the views, so the plain carve keeps
    the top alone (the start of a tall IKEA table sat on its top at 0.83 of its scale); carving
    with each mask dilated by a voxel (``align.hull_dilate``) keeps the legs to the floor and
    grows the hull by no more than about a voxel a side."""
    legs = [A.Box((0.012, 0.55, 0.012), (x, -0.05, z)) for x in (-0.4, 0.4) for z in (-0.3, 0.3)]
    table = A.Union(A.Box((0.45, 0.02, 0.35), (0.0, 0.52, 0.0)), *legs)
    az = np.radians(np.arange(0, 360, 15))
    eyes = [[3 * math.sin(a), 1.4, 3 * math.cos(a)] for a in az]
    cams = dc.Camera.look_at(eyes, [0, 0, 0], [0, 1, 0], (150.0, 150.0, 60.0, 60.0), (120, 120), dtype=torch.float64)
    from helpers import truth

    masks = torch.isfinite(truth(table, cams)[0]).numpy()
    plain, v0 = visual_hull(cams, masks, 48)
    assert plain[:, 1].min() > 0.2, plain[:, 1].min()  # the legs are lost: the top alone (floor: -0.6)
    hull, voxel = visual_hull(cams, masks, 48, dilate=True)
    lo, hi = hull.min(0) - voxel / 2, hull.max(0) + voxel / 2
    assert -0.7 < lo[1] < -0.55, lo  # down to the floor
    # Elsewhere (the top's sides and height) the plain hull's box, grown by a voxel or two.
    lo0, hi0 = plain.min(0) - v0 / 2, plain.max(0) + v0 / 2
    grow = np.r_[lo0[[0, 2]] - lo[[0, 2]], hi - hi0] / np.r_[voxel[[0, 2]], voxel]
    assert (grow > -0.5).all() and (grow < 2.5).all(), grow


def _table():
    """A long low table normalised as DeepSDF's shapes are (bounding box centred, its
    half-diagonal 1 / 1.03): a top and four legs, closed-form boxes."""
    legs = [A.Box((0.05, 0.31, 0.05), (x, -0.04, z)) for x in (-0.72, 0.72) for z in (-0.35, 0.35)]
    return A.Union(A.Box((0.8, 0.04, 0.43), (0.0, 0.31, 0.0)), *legs)


def test_azimuth_gap_tells_an_orbit_from_a_sweep():
    up, centre = np.array([0.0, 1.0, 0.0]), np.zeros(3)
    ring = lambda az: np.stack([np.sin(az), 0.5 + 0 * az, np.cos(az)], 1) * 2.5  # noqa: E731
    assert abs(azimuth_gap(ring(np.radians(np.arange(0, 360, 15))), up, centre) - 15) < 1e-6
    assert abs(azimuth_gap(ring(np.radians(np.linspace(-70, 70, 15))), up, centre) - 220) < 1e-6
    # In any world frame: the gap is about the given up.
    assert abs(azimuth_gap(ring(np.radians(np.linspace(-70, 70, 15))) @ Q.T, Q @ up, centre) - 220) < 1e-6


def _sweep_cameras(t, distance: float) -> dc.Camera:
    """15 cameras [120 x 160] on a phone-like sweep of 140 degrees at 32 degrees elevation, at
    ``distance`` from ``t``, looking at it."""
    az, el = np.radians(np.linspace(-70, 70, 15)), math.radians(32)
    eyes = t + distance * np.stack([np.cos(el) * np.sin(az), np.full_like(az, math.sin(el)), np.cos(el) * np.cos(az)], 1)
    return dc.Camera.look_at(eyes, t.tolist(), [0, 1, 0], (140.0, 140.0, 80.0, 60.0), (120, 160), dtype=torch.float64)


def _sweep(field, s, R, t):
    """``_sweep_cameras`` at 3.0 and their closed-form masks [15, 120, 160] of ``field``
    placed by x_w = s R x_c + t."""
    from helpers import truth

    world = _sweep_cameras(t, 3.0)
    canon = dc.Camera(world.K, world.R @ torch.tensor(R), (world.R @ torch.tensor(t) + world.t) / s, world.size)
    masks = torch.isfinite(truth(field, canon)[0]).numpy()
    assert masks.any((1, 2)).all()
    return world, masks


def test_the_box_that_fits_the_outlines_best_gives_the_objects_axes():
    """A table turned by 37 degrees (off the 7.5-degree grid): the box heading is 37 modulo a
    quarter turn, and sharp; a ball has no axes: no heading is much better than another."""
    from pipeline.stages.align import BOX_AXES, solid_heading, outline_support

    t = np.array([0.2, 0.5, -0.3])
    world, masks = _sweep(_table(), 1.3, Rotation.from_euler("y", 37, degrees=True).as_matrix(), t)
    hull, _ = visual_hull(world, masks, 48)
    heading, sharpness, _ = solid_heading(world, *outline_support(masks), hull, np.eye(3))
    assert abs(math.degrees(heading) - 37) < 1.0, math.degrees(heading)
    assert sharpness < 0.5 * BOX_AXES, sharpness
    world, masks = _sweep(A.Sphere(0.8), 1.3, np.eye(3), t)
    hull, _ = visual_hull(world, masks, 48)
    assert solid_heading(world, *outline_support(masks), hull, np.eye(3))[1] > 0.8


def test_the_box_of_the_outlines_places_what_the_open_arc_hull_gets_wrong():
    """The same table, placed by a known similarity and seen from the sweep: the hull cannot
    close behind, above or below it, so its normalisation overstates the scale and moves the
    centre; the box fitted to the masks' bounding boxes gives both (the table is normalised,
    so the box's half-diagonal times 1.03 is the similarity's scale)."""
    from pipeline.stages.align import fit_solid, outline_support

    s, R, t = 1.3, Rotation.from_euler("y", 30, degrees=True).as_matrix(), np.array([0.2, 0.5, -0.3])
    world, masks = _sweep(_table(), s, R, t)
    hull, voxel = visual_hull(world, masks, 48)
    c0, s0 = _normalisation(hull, voxel, R)
    # The open hull: 13% too big, 0.28 off (mostly below and behind the table).
    assert s0 > 1.1 * s and np.linalg.norm(c0 - t) > 0.1 * s, (s0, c0)
    support, free = outline_support(masks)
    assert 0 < (~free).any(1).sum() < len(free)  # a few views cut the table at the frame's border
    c, half, scale, rms = fit_solid(world, support, free, hull, R)
    # The legs stand 0.08 in from the top's corners, so the box's lower corners overhang the
    # outlines and it comes out a little low (0.42 against 0.455 half-height).
    assert np.allclose(half / (s * np.array([0.8, 0.35, 0.43])), 1, atol=0.1), half
    assert np.linalg.norm(c - t) < 0.04 * s, c  # 0.025 (the hull: 0.21)
    assert abs(scale / s - 1) < 0.03 and rms < 2.0, (scale, rms)


def test_outline_support_is_the_extent_along_each_direction_and_knows_the_border():
    from pipeline.stages.align import outline_support

    m = np.zeros((2, 10, 12), bool)
    m[0, 2:5, 3:9] = True  # rows 2-4, columns 3-8: pixel edges x 3..9, y 2..5
    m[1, 4:10, 0:2] = True  # on the left and bottom borders
    support, free = outline_support(m)
    r = math.sqrt(0.5)
    want = [9, r * (9 + 5), 5, r * (-3 + 5), -3, r * (-3 - 2), -2, r * (9 - 2)]
    assert np.allclose(support[0], want), support[0]
    assert free[0].all()
    # Right and top are inside the frame; left, bottom and every diagonal touching them are not.
    assert free[1].tolist() == [True, False, False, False, False, False, True, True]


def _pedestal_table(foot: str = "disc"):
    """A round pedestal table as a mesh, normalised as DeepSDF's shapes are: a disc top 0.06
    thick, a column, and a foot half the top's width: a disc, or a cross of two bars along x
    and z."""
    import trimesh

    parts = [trimesh.creation.cylinder(r, h, sections=64) for r, h in ((0.75, 0.06), (0.05, 1.1), (0.38, 0.05))]
    for part, y in zip(parts, (0.55, 0.0, -0.55)):
        part.apply_transform(trimesh.transformations.rotation_matrix(-math.pi / 2, [1, 0, 0]))
        part.apply_translation([0, y, 0])
    if foot == "cross":
        parts[2] = trimesh.util.concatenate([trimesh.creation.box(e) for e in ((0.8, 0.05, 0.08), (0.08, 0.05, 0.8))])
        parts[2].apply_translation([0, -0.55, 0])
    mesh = trimesh.util.concatenate(parts)
    v = mesh.vertices - (mesh.vertices.min(0) + mesh.vertices.max(0)) / 2
    return v / (1.03 * np.linalg.norm(v, axis=1).max()), mesh.faces


def test_a_round_solid_places_a_pedestal_table_that_a_box_puts_too_high():
    """A round table with a narrow foot: no box heading fits much better than another, and
    the box sits 0.22 of the size too high (its bottom corners, as wide as the top, would
    reach lower in every elevated view than the foot does, so it rises); the round solid,
    whose foot is free and seen along the diagonals, places it within 0.015."""
    from pipeline.stages.align import BOX_AXES, fit_solid, outline_support, solid_heading

    s, R, t = 1.3, Rotation.from_euler("y", 20, degrees=True).as_matrix(), np.array([0.2, 0.5, -0.3])
    world, masks = _mesh_sweep(*_pedestal_table(), s, R, t)
    hull, _ = visual_hull(world, masks, 48)
    support, free = outline_support(masks)
    heading, sharpness, _ = solid_heading(world, support, free, hull, np.eye(3))
    assert sharpness > BOX_AXES, sharpness
    R0 = Rotation.from_euler("y", heading).as_matrix()
    c_box, _, _, rms_box = fit_solid(world, support, free, hull, R0, "box")
    c, _, scale, rms = fit_solid(world, support, free, hull, R0, "round")
    assert np.linalg.norm(c_box - t) > 0.08 * s, c_box
    assert np.linalg.norm(c - t) < 0.03 * s, c
    assert abs(scale / s - 1) < 0.03, scale
    assert rms < 0.5 * rms_box, (rms, rms_box)
    # A square foot fits a disc worse than a round one does: the round solid is chosen.
    assert fit_solid(world, support, free, hull, R0, "pedestal").rms > 1.5 * rms


def _mesh_sweep(verts, faces, s, R, t):
    """``_sweep_cameras`` at 3.2 (the table whole in every frame) and the masks [15, 120, 160]
    of a canonical mesh placed by x_w = s R x_c + t."""
    from pipeline.stages.lin import Raycaster
    from pipeline.stages.views import mesh_silhouettes

    world = _sweep_cameras(t, 3.2)
    masks = mesh_silhouettes(Raycaster(verts, faces), world, s, R, t)
    assert masks.any((1, 2)).all()
    return world, masks


def test_a_pedestals_square_foot_gives_the_heading_its_round_top_lacks():
    """The round table on a cross of two bars, turned by 20 degrees: the round solid fits its
    outlines nearly alike at every heading, the pedestal (a round top on a square foot) best
    where its square is the cross's hull, 45 degrees from the bars (65), and better than the
    round solid does."""
    from pipeline.stages.align import fit_solid, outline_support, solid_heading

    s, R, t = 1.3, Rotation.from_euler("y", 20, degrees=True).as_matrix(), np.array([0.2, 0.5, -0.3])
    world, masks = _mesh_sweep(*_pedestal_table("cross"), s, R, t)
    hull, _ = visual_hull(world, masks, 48)
    support, free = outline_support(masks)
    heading, sharpness, rms = solid_heading(world, support, free, hull, np.eye(3), "pedestal")
    assert abs(math.degrees(heading) - 65) < 2.0, math.degrees(heading)
    assert sharpness < 0.6, sharpness
    R0 = Rotation.from_euler("y", heading).as_matrix()
    c, _, scale, _ = fit_solid(world, support, free, hull, R0, "pedestal")
    assert np.linalg.norm(c - t) < 0.03 * s and abs(scale / s - 1) < 0.03, (c, scale)
    assert rms < 0.7 * fit_solid(world, support, free, hull, R0, "round").rms
