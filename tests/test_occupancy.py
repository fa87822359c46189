"""Empty-space skipping: the occupancy grid against dense sampling, the skipped march against
the plain one and closed-form intersections, the fallback where the slope bound fails."""
import dataclasses

import pytest
import torch

import dist_core as dc
from dist_core import analytic as A
from dist_core import occupancy
from helpers import Counting, boundary_band, front_camera, truth


def _grid(field, cells, cfg):
    F = dc.QueryCounter(field, 1 << 16)
    with torch.no_grad():
        return occupancy.build(F, dataclasses.replace(cfg, skip_cells=cells), cfg.threshold), F.n


@pytest.mark.parametrize("shape", ["chair", "torus"])
def test_cells_proven_empty_hold_no_surface_on_a_finer_grid(shape):
    field = A.chair() if shape == "chair" else A.Torus(0.5, 0.1)
    cfg = dc.MarchConfig.preset("fast")
    g, n = _grid(field, 24, cfg)
    assert n == g.queries
    empty = (~g.occ & torch.isfinite(g.value)).nonzero()
    # Most of the sphere is proven empty: the grid is worth its queries.
    assert len(empty) > 0.5 * g.queries
    # Every cell proven empty, and the points within a quarter cell of it (samples half a cell
    # apart along a ray rely on them), has one sign and no value below the threshold.
    s = torch.linspace(-0.25, 1.25, 7)
    sub = torch.stack(torch.meshgrid(s, s, s, indexing="ij"), -1).reshape(-1, 3)
    sub = sub[((sub - 0.5).abs() - 0.5).clamp_min(0).norm(dim=-1) <= 0.25 + 1e-6]
    pts = g.lo + (empty[:, None, :].float() + sub[None]) * g.h
    with torch.no_grad():
        f = field(pts.reshape(-1, 3)).reshape(len(empty), -1)
    assert (f.abs() > cfg.threshold).all()
    assert ((f > 0).all(1) | (f < 0).all(1)).all()
    # And every cell the surface crosses is occupied (the sign changes inside it).
    occupied_or_outside = g.occ | ~torch.isfinite(g.value)
    crossed = ~((f > 0).all(1) | (f < 0).all(1))
    assert not crossed.any() and occupied_or_outside.sum() < g.occ.numel()


@pytest.mark.parametrize("preset", ["dynamic", "aggressive", "fast"])
def test_skipped_march_finds_what_the_plain_march_finds(preset):
    # Every pixel as a ray of its own (``uv``): coarse-to-fine frames are not skipped.
    field = A.chair()
    cams = front_camera((48, 64), B=2)
    uv = cams.pixel_grid().reshape(1, -1, 2).expand(2, -1, -1)
    with torch.no_grad():
        plain = dc.render(field, cams, dc.TracerConfig.preset(preset), uv=uv)
        skip = dc.render(field, cams, dc.TracerConfig.preset(preset, skip_cells=24), uv=uv)
    _, z = truth(field, cams)
    true_hit = torch.isfinite(z)
    band = boundary_band(true_hit).reshape(2, -1)
    z, true_hit = z.reshape(2, -1), true_hit.reshape(2, -1)
    assert torch.equal(skip.hit[~band], plain.hit[~band])
    assert (skip.hit != plain.hit).sum() <= 4  # grazing rays at the outline may differ
    assert skip.stats.march_queries < plain.stats.march_queries
    both = skip.hit & true_hit
    assert (skip.depth[both] - z[both]).abs().max() < 1e-3
    # Misses keep a silhouette value: the ray's smallest |f| or, for rays the grid ends, a
    # value above the threshold (no miss looks like a surface).
    miss = ~skip.hit & ~band
    assert (skip.min_abs_sdf[miss] > dc.MarchConfig.preset(preset).threshold).all()


def test_skipping_saves_queries_on_scattered_rays_and_counts_them_all():
    field = Counting(A.chair())
    cams = front_camera((64, 64), B=2)
    g = torch.Generator().manual_seed(0)
    uv = torch.rand(2, 2000, 2, generator=g) * 64
    cfg = dc.TracerConfig.preset("fast")
    with torch.no_grad():
        plain = dc.render(field, cams, cfg, uv=uv)
        field.n = 0
        skip = dc.render(field, cams, dataclasses.replace(cfg, skip_cells=24), uv=uv)
    assert skip.stats.queries == field.n  # the grid's own queries included
    assert skip.stats.march_queries < 0.8 * plain.stats.march_queries
    assert (skip.hit != plain.hit).sum() <= 4
    both = skip.hit & plain.hit
    assert (skip.depth[both] - plain.depth[both]).abs().max() < 1e-4


def test_thin_plate_is_not_skipped():
    plate = A.Plate(thickness=0.004, half_extent=(0.5, 0.5))  # far thinner than a cell (0.083)
    cams = dc.Camera.look_at([0.0, 0.0, 2.0], [0, 0, 0], [0, 1, 0], (40.0, 40.0, 16, 12), (24, 32))
    with torch.no_grad():
        out = dc.render(plate, cams, dc.TracerConfig.preset("fast", skip_cells=24))
    _, z = truth(plate, cams)
    true_hit = torch.isfinite(z)
    assert true_hit.sum() > 100 and out.hit[true_hit].all()
    assert (out.depth[true_hit] - z[true_hit]).abs().max() < 1e-3


def test_a_shape_clipped_by_the_bounding_sphere_still_hits_the_sphere():
    full = A.Constant(-1.0)
    cams = dc.Camera.look_at([0.0, 0.0, 2.5], [0, 0, 0], [0, 1, 0], (20.0, 20.0, 16, 12), (24, 32))
    with torch.no_grad():
        out = dc.render(full, cams, dc.TracerConfig.preset("dynamic", skip_cells=24))
    o, d, _ = cams.rays()
    t0, _, in_bound = dc.rays.ray_sphere(o.reshape(-1, 3), d.reshape(-1, 3), 1.0)
    assert torch.equal(out.hit.reshape(-1), in_bound)
    torch.testing.assert_close(out.dist.reshape(-1)[in_bound], t0[in_bound], atol=1e-5, rtol=0)


def test_a_field_steeper_than_the_bound_is_marched_again_from_the_sphere():
    # 3 x a sphere's distance: the grid proves cells empty that the surface crosses, so some
    # rays start inside; they are marched again without the grid and hit the surface where
    # the closed form says (no false hits, no hit at the sphere's far side).
    sphere = A.Sphere(0.5)
    field = A.Scaled(sphere, 3.0)
    cams = dc.Camera.look_at([0.0, 0.0, 2.5], [0, 0, 0], [0, 1, 0], (60.0, 60.0, 32, 32), (64, 64))
    cfg = dc.MarchConfig.preset("dynamic", skip_cells=24, max_steps=100)
    with torch.no_grad():
        res = dc.trace(field, cams, cfg)
    assert res.unskipped > 0
    o, d, _ = cams.rays()
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    t_true = sphere.intersect(o.double(), d.double()).float()
    true_hit = torch.isfinite(t_true)
    assert not (res.hit & ~true_hit).any()
    both = res.hit & true_hit
    assert (res.t[both] - t_true[both]).abs().max() < 1e-3
    # Rays that met no occupied cell at all are lost (20 of 468 here, along lines of cell
    # centres that all lie more than 0.093 / 3 from the surface): the fallback cannot see them.
    assert both.sum() >= 0.9 * true_hit.sum()


def test_a_camera_inside_the_object_sees_its_exit_with_skipping():
    big = A.Sphere(0.5)
    cams = dc.Camera.look_at([0.0, 0.0, 0.2], [0, 0, -1], [0, 1, 0], (20.0, 20.0, 16, 12), (24, 32))
    with torch.no_grad():
        out = dc.render(big, cams, dc.TracerConfig.preset("dynamic", skip_cells=24))
    _, z = truth(big, cams)
    assert out.hit.all()
    assert (out.depth - z).abs().max() < 1e-3
