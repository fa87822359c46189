"""Tests for dist_core.meshing and dist_core.metrics against independent truth.

Fields here are local closed-form SDFs (torch lambdas), so the tests do not depend on
dist_core.analytic; one test also runs the analytic fields when that module is importable.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from dist_core.meshing import export_mesh, grid_points, marching_cubes, sample_surface
from dist_core.metrics import chamfer, chamfer_meshes, iou


# ----------------------------------------------------------------------------- fields
def sphere(r=0.5, c=(0.0, 0.0, 0.0)):
    c = torch.tensor(c)
    return lambda p: (p - c.to(p)).norm(dim=1) - r


def box(h, c=(0.0, 0.0, 0.0)):
    h, c = torch.tensor(h), torch.tensor(c)

    def f(p):
        q = (p - c.to(p)).abs() - h.to(p)
        return q.clamp(min=0).norm(dim=1) + q.max(dim=1).values.clamp(max=0)

    return f


def torus(major=0.5, minor=0.15):
    def f(p):
        qx = torch.sqrt(p[:, 0] ** 2 + p[:, 2] ** 2) - major
        return torch.sqrt(qx**2 + p[:, 1] ** 2) - minor

    return f


def union(*fs):
    # min of 1-Lipschitz functions is 1-Lipschitz (a bound, exact outside).
    return lambda p: torch.stack([f(p) for f in fs]).min(dim=0).values


def voxel(res, bounds=(-1.0, 1.0)):
    return (bounds[1] - bounds[0]) / (res - 1)


# ----------------------------------------------------------------------------- marching cubes
def test_sphere_vertices_on_surface_volume_and_orientation():
    res, r = 64, 0.5
    h = voxel(res)
    v, f = marching_cubes(sphere(r), resolution=res, skip_empty=False)
    assert v.dtype == np.float64 and v.shape[1] == 3 and f.shape[1] == 3
    assert np.issubdtype(f.dtype, np.integer)
    # Linear interpolation of |x| - r along a cell edge misplaces the root by at most
    # ~h^2 / (8 r) (second derivative of the SDF <= 1/|x|): 0.0079 h here. A one-voxel
    # index bug (DeepSDF's /resolution mapping) would show up as ~h.
    err = np.abs(np.linalg.norm(v, axis=1) - r)
    assert err.max() < 0.02 * h, err.max() / h
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight
    # Chord faces sit inside the sphere: relative volume deficit O((h / r)^2) ~ 2.4e-3.
    vol_true = 4.0 / 3.0 * math.pi * r**3
    assert mesh.volume > 0  # outward (toward positive sdf) winding
    assert abs(mesh.volume - vol_true) / vol_true < 0.01
    # Every face normal points away from the centre.
    centroids = v[f].mean(axis=1)
    assert (np.einsum("ij,ij->i", mesh.face_normals, centroids) > 0).all()


def test_offcentre_shapes_not_shifted_asymmetric_bounds():
    bounds = (-0.7, 1.3)
    res = 41
    h = voxel(res, bounds)
    # Off-centre sphere: the vertex bbox centre is the sphere centre (error << a voxel).
    c = np.array([0.23, 0.41, 0.17])
    v, f = marching_cubes(sphere(0.45, tuple(c)), resolution=res, bounds=bounds)
    bb_centre = 0.5 * (v.min(0) + v.max(0))
    assert np.abs(bb_centre - c).max() < 0.05 * h
    assert np.abs(np.linalg.norm(v - c, axis=1) - 0.45).max() < 0.03 * h
    # Anisotropic off-centre box, faces off the grid planes: the SDF is linear across a
    # flat face, so MC places its vertices exactly there; also pins the x/y/z axis order.
    hb = np.array([0.5, 0.32, 0.21])
    cb = np.array([0.31, 0.27, 0.36])
    v, f = marching_cubes(box(tuple(hb), tuple(cb)), resolution=res, bounds=bounds)
    np.testing.assert_allclose(v.min(0), cb - hb, atol=1e-5)
    np.testing.assert_allclose(v.max(0), cb + hb, atol=1e-5)
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.volume > 0


def test_grid_points_match_sampling():
    seen = []

    def rec(p):
        seen.append(p.clone())
        return p.norm(dim=1) - 0.5

    marching_cubes(rec, resolution=9, bounds=(-0.5, 1.5), skip_empty=False, chunk=100)
    # Each call of at most 100 points is padded to a multiple of 64 with copies of its last point.
    assert [len(p) for p in seen] == [128] * 7 + [64]
    real = [100] * 7 + [29]
    for p, n in zip(seen, real):
        assert (p[n:] == p[n - 1]).all()
    pts = torch.cat([p[:n] for p, n in zip(seen, real)]).double().numpy()
    g = grid_points(9, (-0.5, 1.5)).reshape(-1, 3)
    np.testing.assert_allclose(pts, g, atol=1e-7)
    assert g[0, 0] == -0.5 and abs(g[-1, 0] - 1.5) < 1e-12


CASES = {
    "sphere": (sphere(0.5, (0.03, -0.02, 0.01)), 64),
    "torus": (torus(0.5, 0.15), 64),
    "union_of_boxes": (
        union(box((0.3, 0.2, 0.25), (-0.35, 0.1, 0.0)), box((0.2, 0.4, 0.2), (0.2, -0.1, 0.15)),
              box((0.1, 0.1, 0.1), (0.6, 0.6, -0.6))),
        57,
    ),
}


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("chunk", [65536, 777])
def test_skip_empty_identical_to_dense(name, chunk):
    fn, res = CASES[name]
    v0, f0, s0 = marching_cubes(fn, resolution=res, skip_empty=False, return_stats=True)
    v1, f1, s1 = marching_cubes(fn, resolution=res, skip_empty=True, chunk=chunk, return_stats=True)
    assert len(f0) > 0
    assert np.array_equal(v0, v1)
    assert np.array_equal(f0, f1)
    assert s0["queries"] == res**3
    assert s1["queries"] < 0.5 * res**3, s1


def test_skip_empty_nonzero_level_and_lipschitz_and_chunking():
    fn = sphere(0.4)
    v0, f0 = marching_cubes(fn, resolution=48, level=0.1, skip_empty=False)
    v1, f1 = marching_cubes(fn, resolution=48, level=0.1, skip_empty=True, chunk=777)
    assert np.array_equal(v0, v1) and np.array_equal(f0, f1)
    assert np.abs(np.linalg.norm(v0, axis=1) - 0.5).max() < 0.02 * voxel(48)
    # A 2-Lipschitz field: skipping with lipschitz=2 is still exact.
    g = lambda p: 2.0 * (p.norm(dim=1) - 0.5)  # noqa: E731
    v0, f0 = marching_cubes(g, resolution=48, skip_empty=False)
    v1, f1, s = marching_cubes(g, resolution=48, lipschitz=2.0, return_stats=True)
    assert np.array_equal(v0, v1) and np.array_equal(f0, f1)
    assert s["queries"] < 48**3


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_skip_empty_identical_to_dense_on_a_decoder(dtype):
    """A fitted DeepSDF decoder (and its bf16 marching copy, as the export stage meshes it):
    the sparse mesh is the dense one, array for array, at a fraction of the queries."""
    import dist_core as dc
    from test_renderer import _fitted_small_decoder

    if dtype == "bfloat16" and not dc.bf16_supported():
        pytest.skip("no fast bf16 on this CPU")
    dec, code = _fitted_small_decoder()
    field = dec.bind(code).for_marching(getattr(torch, dtype))
    v0, f0 = marching_cubes(field, resolution=72, skip_empty=False)
    v1, f1, s = marching_cubes(field, resolution=72, lipschitz=2.0, chunk=5000, return_stats=True)
    assert len(f0) > 1000
    assert np.array_equal(v0, v1) and np.array_equal(f0, f1)
    assert s["queries"] < 0.2 * 72**3


def test_trust_caps_the_proofs_of_a_field_that_is_no_distance_beyond_a_clamp():
    """Like a DeepSDF decoder past its training clamp: a distance within 0.1 of the surface,
    steep (x50) beyond. Its large values prove nothing; capped at the clamp they are exact."""
    base = CASES["union_of_boxes"][0]

    def steep(p):
        f = base(p)
        return torch.where(f.abs() < 0.1, f, torch.sign(f) * (0.1 + 50 * (f.abs() - 0.1)))

    v0, f0 = marching_cubes(steep, resolution=57, skip_empty=False)
    v1, f1 = marching_cubes(steep, resolution=57)
    assert len(f1) < len(f0)  # without the cap, whole parts are "proven" empty
    v2, f2, s = marching_cubes(steep, resolution=57, trust=0.1, return_stats=True)
    assert np.array_equal(v0, v2) and np.array_equal(f0, f2)
    assert s["queries"] < 0.5 * 57**3


def test_skipped_points_have_the_dense_sign():
    """Every grid point the sparse pass did not evaluate has a proven value of the dense sign."""
    from dist_core import meshing

    fn = CASES["union_of_boxes"][0]
    R = 57
    lo, v = -1.0, voxel(R)
    ev = meshing._Evaluator(fn, R, lo, v, 4096, torch.device("cpu"), torch.float32)
    stats = meshing._new_stats(R)
    vol = meshing._sparse_volume(ev, 0.0, 1.0, math.inf, stats)
    dense = fn(torch.from_numpy(grid_points(R).reshape(-1, 3)).float()).numpy().reshape(R, R, R)
    assert stats["queries"] < 0.5 * R**3
    assert np.array_equal(np.sign(vol), np.sign(dense))


@pytest.mark.parametrize("skip", [False, True])
def test_no_surface_gives_empty_mesh(skip):
    for fn in (lambda p: p.norm(dim=1) + 1.0, lambda p: -p.norm(dim=1) - 1.0,
               lambda p: torch.zeros(p.shape[0]) + 0.3):
        v, f, s = marching_cubes(fn, resolution=24, skip_empty=skip, return_stats=True)
        assert v.shape == (0, 3) and f.shape == (0, 3)
        assert s["queries"] > 0
        if skip:
            assert s["queries"] < 24**3
    # Surface entirely outside the bounds.
    v, f = marching_cubes(sphere(0.2, (3.0, 0.0, 0.0)), resolution=16)
    assert len(v) == 0 and len(f) == 0


def test_module_field_and_dtype():
    class Sph(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.r = torch.nn.Parameter(torch.tensor(0.5, dtype=torch.float64))

        def forward(self, p):
            return p.norm(dim=1, keepdim=True) - self.r  # [P, 1] output is accepted

    m = Sph()
    v, f = marching_cubes(m, resolution=32, dtype=torch.float64)
    assert np.abs(np.linalg.norm(v, axis=1) - 0.5).max() < 0.02 * voxel(32)
    assert m.r.grad is None


def test_analytic_fields_if_available():
    analytic = pytest.importorskip("dist_core.analytic")
    for fld in (analytic.Sphere(), analytic.Box(), analytic.Torus()):
        v0, f0 = marching_cubes(fld, resolution=40, skip_empty=False)
        v1, f1 = marching_cubes(fld, resolution=40, skip_empty=True)
        assert len(f0) > 0
        assert np.array_equal(v0, v1) and np.array_equal(f0, f1)
        assert trimesh.Trimesh(v0, f0, process=False).volume > 0


# ----------------------------------------------------------------------------- sampling / export
def test_sample_surface_deterministic_on_surface_area_weighted():
    ext = np.array([2.0, 1.0, 0.5])
    bm = trimesh.creation.box(extents=ext)
    a = sample_surface(bm.vertices, bm.faces, 20000, seed=3)
    b = sample_surface(torch.from_numpy(bm.vertices), torch.from_numpy(bm.faces), 20000, seed=3)
    c = sample_surface(bm.vertices, bm.faces, 20000, seed=4)
    assert a.shape == (20000, 3)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    # On the box surface: max_i |x_i| / (ext_i / 2) == 1.
    s = np.abs(a) / (ext / 2)
    np.testing.assert_allclose(s.max(axis=1), 1.0, atol=1e-12)
    assert (s <= 1 + 1e-12).all()
    # Area weighting: the two z faces carry 2 * 2 / (2 * (2 + 1 + 0.5)) = 4/7 of the area.
    on_z = np.isclose(np.abs(a[:, 2]), ext[2] / 2, atol=1e-12)
    assert abs(on_z.mean() - 4 / 7) < 0.02
    # Sphere mesh from MC: samples lie on the chords, within the MC accuracy + sag.
    res = 48
    v, f = marching_cubes(sphere(0.5), resolution=res)
    p = sample_surface(v, f, 5000, seed=0)
    assert np.abs(np.linalg.norm(p, axis=1) - 0.5).max() < 0.05 * voxel(res)
    with pytest.raises(ValueError):
        sample_surface(np.zeros((0, 3)), np.zeros((0, 3), int), 10)


@pytest.mark.parametrize("ext", ["ply", "obj"])
def test_export_roundtrip(tmp_path, ext):
    v, f = marching_cubes(sphere(0.5), resolution=24)
    path = tmp_path / f"m.{ext}"
    export_mesh(path, v, f)
    m = trimesh.load(str(path), process=False, force="mesh")
    assert len(m.faces) == len(f)
    vol = trimesh.Trimesh(v, f, process=False).volume
    assert abs(m.volume - vol) < 1e-5
    with pytest.raises(ValueError):
        export_mesh(tmp_path / "m.xyz", v, f)


# ----------------------------------------------------------------------------- metrics
def brute_chamfer(a, b):
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    return d2.min(1).mean() + d2.min(0).mean()


def test_chamfer_vs_bruteforce_symmetric_and_torch():
    rng = np.random.default_rng(0)
    for n, m in ((300, 200), (1, 57), (64, 64)):
        a = rng.normal(size=(n, 3))
        b = rng.normal(size=(m, 3)) * 0.7 + 0.1
        ref = brute_chamfer(a, b)
        assert abs(chamfer(a, b) - ref) < 1e-9
        assert chamfer(a, b) == chamfer(b, a)
        assert abs(chamfer(torch.from_numpy(a).float(), torch.from_numpy(b)) - ref) < 1e-5
    assert chamfer(a, a) == 0.0
    with pytest.raises(ValueError):
        chamfer(np.zeros((0, 3)), a)


def test_chamfer_shifted_plane():
    rng = np.random.default_rng(1)
    d = 0.05
    p = np.c_[rng.random((20000, 2)), np.zeros(20000)]
    # Exact copy shifted along the normal: every nearest neighbour is the point's own copy.
    assert abs(chamfer(p, p + [0, 0, d]) - 2 * d * d) < 1e-12
    # Independent dense draws: 2 d^2 plus the in-plane NN term ~ 2 / (pi N) = 3e-5.
    q = np.c_[rng.random((20000, 2)), np.full(20000, d)]
    val = chamfer(p, q)
    assert 2 * d * d < val < 2 * d * d * 1.1


def test_chamfer_meshes_concentric_spheres():
    a = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    b = trimesh.creation.icosphere(subdivisions=5, radius=0.52)
    val = chamfer_meshes(a.vertices, a.faces, b.vertices, b.faces, n_points=30000, seed=0)
    # 2 * 0.02^2 = 8e-4, plus the in-surface sampling term 2 * area / (pi N) ~ 7e-5.
    assert 7.6e-4 < val < 9.5e-4, val
    again = chamfer_meshes(a.vertices, a.faces, b.vertices, b.faces, n_points=30000, seed=0)
    assert val == again


def test_iou():
    a = np.zeros((4, 4, 4), bool)
    b = np.zeros((4, 4, 4), bool)
    a[:2] = True  # 32 cells
    b[1:3] = True  # 32 cells, 16 shared
    assert iou(a, b) == pytest.approx(16 / 48)
    assert iou(torch.from_numpy(a), torch.from_numpy(a)) == 1.0
    assert iou(a, ~a) == 0.0
    assert iou(np.zeros(5, bool), np.zeros(5, bool)) == 1.0
    with pytest.raises(ValueError):
        iou(a, b[:2])
