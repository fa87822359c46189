"""Shape sources: procedural categories (valid, deterministic, varied), mesh loading and
normalisation, winding-number signs on closed, holed, double-sided and inverted meshes, and
DeepSDF sample files."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

import dist_core as dc

from pipeline.priors import samples as sdf_samples, signs
from pipeline.priors.samples import SamplingConfig
from pipeline.priors.shapes import CATEGORIES, VARIANTS, list_meshes, load_shape, make
from pipeline.priors.config import MeshFolderConfig, SourceConfig
from pipeline.priors.shapes.meshes import MeshError, augmented, load_mesh, part_labels
from pipeline.priors.shapes.sources import resolve_sources
from pipeline.priors.shapes.primitives import BUFFER, Cone, Cylinder, RoundCone, rotation
from pipeline.priors.shapes.winding import inside, parity_odd, winding_numbers

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "shapes"


def _sphere(n: int, r: float, seed: int = 0) -> np.ndarray:
    d = np.random.default_rng(seed).normal(size=(n, 3))
    return r * d / np.linalg.norm(d, axis=1, keepdims=True)


def _grid(n: int) -> np.ndarray:
    a = np.linspace(-1, 1, n)
    return np.stack(np.meshgrid(a, a, a, indexing="ij"), -1).reshape(-1, 3)


# -- procedural -------------------------------------------------------------------------------

@pytest.mark.parametrize("category", CATEGORIES)
def test_generator_gives_a_valid_canonical_field(category):
    for seed in (0, 1, 2):
        s = make(category, seed)
        grid = s.sdf(_grid(40))
        assert grid.min() < 0, "no interior"
        # Everything lies inside radius 1 / 1.03; just outside it the field is positive.
        assert (s.sdf(_sphere(4000, 1.0 / BUFFER + 0.005)) > 0).all()
        assert (s.sdf(_sphere(2000, 1.0)) > 0).all()
        v, f = s.mesh(64)
        r = np.linalg.norm(v, axis=1).max()
        assert 0.9 < r <= 1.0 / BUFFER + 1e-3, r
        lo, hi = v.min(0), v.max(0)
        assert np.abs((lo + hi) / 2).max() < 0.02  # bbox centred
        assert trimesh.Trimesh(v, f).is_watertight


@pytest.mark.parametrize("category", CATEGORIES)
def test_generator_is_deterministic_and_seeds_differ(category):
    probe = np.random.default_rng(1).uniform(-1, 1, (3000, 3))
    a, b, c = make(category, 7).sdf(probe), make(category, 7).sdf(probe), make(category, 8).sdf(probe)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.02
    assert make(category, 7).description == make(category, 7).description


@pytest.mark.parametrize("category", CATEGORIES)
def test_variants_are_all_reached(category):
    seen = {k: set() for k in VARIANTS[category]}
    for seed in range(120):
        d = make(category, seed).description
        for k in seen:
            seen[k].add(d[k])
    for k, values in VARIANTS[category].items():
        assert seen[k] == set(values), (k, seen[k])


def test_primitives_are_exact_distances():
    """Against the distance to a dense sampling of each primitive's surface."""
    q = np.random.default_rng(0).uniform(-0.8, 0.8, (300, 3))
    for f in (Cylinder(0.3, 0.2, 0.05), Cone(0.3, 0.1, 0.25), RoundCone(0.2, 0.08, 0.5)):
        v, faces = dc.marching_cubes(f, resolution=160)
        ref, _ = cKDTree(dc.sample_surface(v, faces, 200000, seed=0)).query(q)
        with torch.no_grad():
            d = f(torch.tensor(q, dtype=torch.float32)).numpy()
        np.testing.assert_allclose(np.abs(d), ref, atol=0.01)
        clear = ref > 0.02  # away from the meshed surface the mesh's inside is exact
        np.testing.assert_array_equal((d < 0)[clear], inside(v, faces, q[clear]))


# -- meshes -----------------------------------------------------------------------------------

@pytest.mark.parametrize("suffix", [".obj", ".ply", ".off"])
def test_mesh_normalisation(tmp_path, suffix):
    a = trimesh.creation.box((1.0, 2.0, 0.5))
    b = trimesh.creation.icosphere(radius=0.3)
    b.apply_translation((2.0, 0.5, 0.0))
    path = tmp_path / f"two_parts{suffix}"
    trimesh.util.concatenate([a, b]).apply_translation((5, -3, 1)).export(path)
    s = load_shape(path, "thing", rotate_y_deg=90)
    assert s.name == f"{tmp_path.name}/two_parts"
    r = np.linalg.norm(s.verts, axis=1)
    assert r.max() == pytest.approx(1.0 / BUFFER, abs=1e-9)
    np.testing.assert_allclose((s.verts.min(0) + s.verts.max(0)) / 2, 0, atol=1e-9)
    assert s.labels.max() == 1  # two parts
    # The saved normalisation maps the file back: x_c = scale * (R_y x - centre).
    v, _ = load_mesh(path)
    n = s.normalisation
    back = n["scale"] * (v @ rotation("y", n["rotate_y_deg"]).T - n["centre_rotated"])
    np.testing.assert_allclose(back, s.verts, atol=1e-9)


def test_any_mesh_folder_is_a_source(tmp_path):
    for i, suffix in enumerate([".obj", ".ply", ".off"]):
        trimesh.creation.box((1, 1, 1 + i)).export(tmp_path / f"m{i}{suffix}")
    (tmp_path / "notes.txt").write_text("not a mesh")
    paths = list_meshes(tmp_path)
    assert [p.name for p in paths] == ["m0.obj", "m1.ply", "m2.off"]
    for p in paths:
        s = load_shape(p, "box")
        assert s.sdf(np.zeros((1, 3)))[0] < 0 and s.sdf(np.ones((1, 3)))[0] > 0


def test_augmented_copies_are_new_meshes_with_their_own_distances(tmp_path):
    """A mirrored copy's SDF at mirrored points is the original's; a stretched copy is the
    stretched box, normalised again, with its exact distances (not stretched ones)."""
    box = trimesh.creation.box((1.0, 0.5, 0.25))
    box.apply_translation((0.3, 0.0, 0.0))  # off-centre in x, so the mirror matters
    wedge = trimesh.creation.cone(radius=0.2, height=0.4)
    wedge.apply_translation((0.6, 0.1, 0.0))
    trimesh.util.concatenate([box, wedge]).export(tmp_path / "thing.ply")
    s = load_shape(tmp_path / "thing.ply", "thing")
    m = augmented(s, mirror=True)
    assert m.name == s.name + "~mirror" and m.normalisation["augment"] == "mirror"
    pts = np.random.default_rng(0).uniform(-1, 1, (500, 3))
    np.testing.assert_allclose(m.sdf(pts * [-1, 1, 1]), s.sdf(pts), atol=1e-5)
    trimesh.creation.box((1.0, 0.5, 0.25)).export(tmp_path / "box.ply")
    b = load_shape(tmp_path / "box.ply", "thing")
    st = augmented(b, stretch=(1.0, 2.0, 1.0))
    assert st.name == b.name + "~s1x2x1"
    assert np.linalg.norm(st.verts, axis=1).max() == pytest.approx(1.0 / BUFFER, abs=1e-9)
    ext = st.verts.max(0) - st.verts.min(0)
    ext0 = b.verts.max(0) - b.verts.min(0)
    assert ext[1] / ext[0] == pytest.approx(2 * ext0[1] / ext0[0], rel=1e-9)
    # exact distance above the stretched box's top face: the gap, not the stretched gap
    top = st.verts[:, 1].max()
    q = np.array([[0.0, top + 0.05, 0.0]])
    assert st.sdf(q)[0] == pytest.approx(0.05, abs=1e-5)
    with pytest.raises(ValueError):
        augmented(s, mirror=True, stretch=(1.0, 1.1, 1.0))


def test_mesh_folder_augmentation_adds_copies_and_never_to_validation(tmp_path):
    for i in range(3):
        trimesh.creation.box((1, 1, 1 + 0.3 * i)).export(tmp_path / f"m{i}.ply")
    src = SourceConfig(category="box", procedural=False, meshes=[MeshFolderConfig(
        folder=str(tmp_path), validation=["m2"], repeat=2, mirror=True, stretch=[[1.0, 1.2, 1.0]])])
    split = resolve_sources(src)
    stem = tmp_path.name
    assert [s.name for s in split.train] == [f"{stem}/m0", f"{stem}/m0~mirror", f"{stem}/m0~s1x1.2x1",
                                             f"{stem}/m1", f"{stem}/m1~mirror", f"{stem}/m1~s1x1.2x1"]
    assert split.repeats == [2] * 6 and [s.name for s in split.validation] == [f"{stem}/m2"]
    src.meshes[0].stretch = [[1.0, 0.0, 1.0]]
    with pytest.raises(MeshError, match="stretch"):
        resolve_sources(src)


# -- signs ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def chair_mesh():
    return make("chair", 4).mesh(64)


def test_winding_sign_on_closed_and_holed_mesh(chair_mesh):
    v, f = chair_mesh
    p = sdf_samples.near_surface_points(v, f, 4000, seed=0)
    exact = inside(v, f, p)
    import open3d as o3d
    import open3d.core as o3c

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3c.Tensor(v.astype(np.float32)), o3c.Tensor(f.astype(np.uint32)))
    # Open3D's ray-parity sign is exact on a closed mesh.
    ref = scene.compute_signed_distance(o3c.Tensor(p.astype(np.float32))).numpy() < 0
    assert (exact == ref).mean() >= 0.999
    assert signs.holed_agreement(v, f, drop=0.1, n=4000) >= 0.99


def test_winding_numbers_match_brute_force(chair_mesh):
    v, f = chair_mesh
    p = sdf_samples.near_surface_points(v, f, 300, seed=3)
    fast = winding_numbers(v, f, p)[:, 0]
    exact = winding_numbers(v, f, p, beta=1e9, dtype=np.float64)[:, 0]  # every cluster exact
    assert np.abs(fast - exact).max() < 0.01


def test_double_sided_and_inverted_parts(tmp_path):
    box = trimesh.creation.box((1, 1, 1))
    inv = trimesh.creation.box((0.5, 0.5, 0.5))
    inv.apply_translation((1.5, 0, 0))
    inv.faces = inv.faces[:, ::-1]  # inverted part
    double = trimesh.Trimesh(box.vertices, np.concatenate([box.faces, box.faces[:, ::-1]]))
    path = tmp_path / "m.obj"
    trimesh.util.concatenate([double, inv]).export(path)
    v, f = load_mesh(path)
    q = np.array([[0.0, 0, 0], [1.5, 0, 0], [0.8, 0, 0], [3, 0, 0]])
    np.testing.assert_array_equal(inside(v, f, q, part_labels(f, len(v))), [True, True, False, False])


def test_parity_vote_on_closed_open_and_overlapping_boxes():
    """Closed form: from the centre of a cube with its top removed, the top subtends 1/6 of
    the sphere of directions, so 5/6 of the rays cross the box an odd number of times."""
    box = trimesh.creation.box((1, 1, 1))
    top = box.face_normals[:, 1] > 0.5
    q = np.array([[0.0, 0, 0], [0.0, 0, 2.0]])
    closed = parity_odd(box.vertices, box.faces, q, n_rays=4000, seed=1)[:, 0]
    np.testing.assert_array_equal(closed, [1.0, 0.0])
    open_top = parity_odd(box.vertices, box.faces[~top], q, n_rays=4000, seed=1)[:, 0]
    assert open_top[0] == pytest.approx(5 / 6, abs=0.02) and open_top[1] <= 0.02
    # Two overlapping parts: the shared region is crossed twice by every ray (even) for the
    # mesh as a whole, once per part: inside.
    other = box.copy()
    other.apply_translation((0.5, 0.2, 0.1))  # no coplanar faces
    both = trimesh.util.concatenate([box, other])
    lab = np.repeat([0, 1], len(box.faces))
    mid = np.array([[0.25, 0, 0]])
    np.testing.assert_array_equal(parity_odd(both.vertices, both.faces, mid, lab, n_rays=64)[0], [1.0, 1.0])
    assert parity_odd(both.vertices, both.faces, mid, n_rays=64)[0, 0] == 0.0


def test_parity_vote_matches_the_exact_sign_of_a_closed_mesh(chair_mesh):
    v, f = chair_mesh
    p = sdf_samples.near_surface_points(v, f, 4000, seed=0)
    import open3d as o3d
    import open3d.core as o3c

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3c.Tensor(v.astype(np.float32)), o3c.Tensor(f.astype(np.uint32)))
    ref = scene.compute_signed_distance(o3c.Tensor(p.astype(np.float32))).numpy() < 0
    assert ((parity_odd(v, f, p)[:, 0] > 0.5) == ref).mean() >= 0.999


@pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data not here")
def test_real_mesh_signs_agree_with_visibility():
    s = load_shape(REAL / "chairs" / "ChairNoArms2.obj", "chair", -90)
    r = signs.visibility_agreement(s, n=3000)
    assert r["agree"] >= 0.99
    # Rotated so the backrest is at -z, as in the procedural chairs.
    back = s.verts[s.verts[:, 1] > 0.4]
    assert back[:, 2].mean() < -0.2


@pytest.mark.skipif(not REAL.is_dir(), reason="../shared/data not here")
def test_the_worst_real_mesh_disagrees_only_where_the_vote_sees_through_an_opening():
    # ChairArms6's seat is a shell open underneath: inside by winding number, while some of
    # the vote's rays leave through the opening. (README: the sign table.)
    shape = load_shape(REAL / "chairs" / "ChairArms6.obj", "chair")
    near = signs.near_signs(shape, n=3000)
    r = signs.visibility_agreement(shape, n=3000, near=near)
    assert r["agree"] < 0.95 and r["agree_decisive"] > 0.99
    assert r["win_inside_vote_outside"] >= 0.95 * (1 - r["agree"])
    # The parity vote counts crossings, not escapes: the opening's rays are a minority.
    assert signs.parity_agreement(shape, n=3000, near=near)["agree"] >= 0.98


# -- sample files -----------------------------------------------------------------------------

def test_sample_files_have_the_deepsdf_layout(tmp_path):
    shape = make("table", 3)
    cfg = SamplingConfig(n=3000)
    path = sdf_samples.cached(shape, cfg, tmp_path)
    assert path.parent == tmp_path / "table"
    with np.load(path) as z:
        assert set(z.files) == {"pos", "neg"}
        pos, neg = z["pos"], z["neg"]
    assert pos.shape[1] == neg.shape[1] == 4 and pos.dtype == np.float32
    assert len(pos) + len(neg) == 3000
    assert (pos[:, 3] > 0).all() and (neg[:, 3] <= 0).all()
    pts = np.concatenate([pos, neg])[:, :3]
    assert np.abs(pts).max() <= 1.0 + 0.5  # near-surface noise can leave the cube a little
    uniform = (np.abs(pts) <= 1).all(1).mean()
    assert uniform > 0.9
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["normalisation"]["scale"] > 0 and meta["pos"] == len(pos)
    mtime = path.stat().st_mtime_ns
    assert sdf_samples.cached(shape, cfg, tmp_path) == path and path.stat().st_mtime_ns == mtime
    assert sdf_samples.cached(shape, SamplingConfig(n=2000), tmp_path) != path
    # Near-surface share: about 94% within a few std of the surface.
    d = np.abs(np.concatenate([pos, neg])[:, 3])
    assert (d < 0.25).mean() > 0.93
