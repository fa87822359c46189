"""The Lin et al.-style baseline (``method=lin``): the mesh pieces against closed forms and
finite differences, a known translation recovered from a photographed pair, and the method
and DIST's photometric-only mode end to end."""
import csv
import json
import math

import numpy as np
import pytest
import torch
import trimesh

import dist_core as dc
from dist_core import analytic as A
from dist_core import meshops
from pipeline.stages.lin import Raycaster, chamfer_2d, pair_photometric

from test_recon import FAST, _cli, scene  # noqa: F401  (the handheld fixture)

SIZE = (64, 64)
K = torch.tensor([70.0, 70.0, 32.0, 32.0])


def _sphere(r=0.5, subdivisions=3):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=r)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _view(az_deg, dist=2.5, el_deg=10.0):
    a, e = math.radians(az_deg), math.radians(el_deg)
    eye = [dist * math.cos(e) * math.sin(a), dist * math.sin(e), dist * math.cos(e) * math.cos(a)]
    return dc.Camera.look_at(eye, [0, 0, 0], [0, 1, 0], K, SIZE, dtype=torch.float64)


def test_lifted_points_are_the_ray_casters_hits_and_their_gradient_matches_finite_differences():
    verts, faces = _sphere()
    rc = Raycaster(verts, faces)
    cam = _view(30.0)
    face, bary, uv = rc.pixels(cam)
    hit = np.flatnonzero(face >= 0)
    assert len(hit) > 500
    o, d, _ = cam.rays(torch.tensor(uv[hit][None]))
    _, _, t = rc.cast(o[0].numpy(), d[0].numpy())
    V = torch.tensor(verts, requires_grad=True)
    ft = torch.as_tensor(faces)
    p = meshops.lift(V, ft, torch.as_tensor(face[hit]), torch.as_tensor(bary[hit]))
    # the lifted point is where the ray met the mesh (Open3D casts in float32)
    assert np.abs(p.detach().numpy() - (o[0].numpy() + t[:, None] * d[0].numpy())).max() < 1e-5

    # d/dV of a function of the points' images in another view, against central differences
    # (faces and barycentrics fixed, as the rasteriser holds them).
    other = _view(60.0)

    def f(Vx):
        q = meshops.lift(Vx, ft, torch.as_tensor(face[hit]), torch.as_tensor(bary[hit]))
        uv2, z = other.project(q[None])
        return (torch.sin(uv2[0] / 7.0).sum() + z.sum())

    (g,) = torch.autograd.grad(f(V), V)
    rng = np.random.default_rng(0)
    used = np.unique(faces[face[hit]])
    for vi in rng.choice(used, 5, replace=False):
        for axis in range(3):
            e = torch.zeros_like(V)
            e[vi, axis] = 1e-6
            fd = (f(V.detach() + e) - f(V.detach() - e)).item() / 2e-6
            assert g[vi, axis].item() == pytest.approx(fd, rel=1e-5, abs=1e-6)


def test_iso_vertices_move_along_the_normal_by_the_change_of_the_level_set():
    # A sphere |x| - r: its zero set grows with r, d v / d r = the unit normal x / |x|.
    verts, _ = _sphere(0.5)
    sphere = A.Sphere(0.5)
    v = meshops.iso_vertices(sphere, torch.tensor(verts, dtype=torch.float32))
    assert torch.allclose(v.detach(), torch.tensor(verts, dtype=torch.float32), atol=1e-7)
    w = torch.randn(v.shape, generator=torch.Generator().manual_seed(0))
    (g,) = torch.autograd.grad((v * w).sum(), sphere.radius)
    n = torch.tensor(verts / np.linalg.norm(verts, axis=1, keepdims=True), dtype=torch.float32)
    assert g.item() == pytest.approx((n * w).sum().item(), rel=1e-4)


def test_halfway_camera_between_two_orbit_views():
    a, b, mid = _view(20.0), _view(60.0), _view(40.0)
    h = meshops.halfway(a, b)
    # on the orbit's chord: the middle camera's direction, looking at the same target
    c = 0.5 * (a.centers + b.centers)
    assert torch.allclose(h.centers, c, atol=1e-12)
    assert torch.allclose(h.R, mid.R, atol=1e-9)
    assert torch.allclose(meshops.halfway(a, a).R, a.R, atol=1e-12)


def test_rim_edges_outline_the_sphere_and_chamfer_2d_of_equal_sets_is_zero():
    verts, faces = _sphere(0.5, subdivisions=4)
    cam = _view(0.0, dist=4.0, el_deg=0.0)
    rim = meshops.rim_edges(verts, faces, cam.centers[0].numpy())
    mid = torch.tensor(0.5 * (verts[rim[:, 0]] + verts[rim[:, 1]]))
    uv, _ = cam.project(mid[None])
    r = (uv[0] - 32.0).norm(dim=1)
    # the silhouette of a sphere of radius 0.5 seen from 4: radius f * r / sqrt(d^2 - r^2)
    expect = 70.0 * 0.5 / math.sqrt(16 - 0.25)
    assert len(rim) > 40 and (r - expect).abs().max() < 0.03 * expect
    a = torch.rand(50, 2, dtype=torch.float64)
    assert chamfer_2d(a, a).item() == 0 and chamfer_2d(a, a + 0.1).item() > 0.1


def _texture(p: np.ndarray) -> np.ndarray:
    """Colours [N, 3] of world points [N, 3]: smooth stripes in three directions."""
    return 0.5 + 0.4 * np.stack([np.sin(9 * p[:, 0] + 2 * p[:, 1]), np.sin(8 * p[:, 1] - 3 * p[:, 2]),
                                 np.sin(7 * p[:, 2] + 5 * p[:, 0])], 1)


def _photograph(verts, faces, cam) -> torch.Tensor:
    """The textured mesh seen by ``cam`` [H, W, 3] (the texture on a far sphere behind it)."""
    rc = Raycaster(verts, faces)
    o, d, _ = cam.rays()
    o, d = o[0].numpy(), d[0].numpy()
    _, _, t = rc.cast(o, d)
    far = np.isinf(t)
    p = o + np.where(far, 6.0, t)[:, None] * d
    return torch.tensor(_texture(p).reshape(*cam.size, 3))


def test_a_known_translation_of_the_mesh_is_recovered_from_a_pair():
    verts, faces = _sphere(0.5, subdivisions=4)
    verts = verts * np.array([1.0, 0.8, 1.2])  # not a sphere: a shift changes what each view sees
    a, b = _view(10.0), _view(40.0)
    img_a, img_b = _photograph(verts, faces, a), _photograph(verts, faces, b)
    true = torch.tensor([0.06, -0.04, 0.05], dtype=torch.float64)
    shift = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([shift], lr=0.005)
    base = torch.tensor(verts) - true  # the mesh starts displaced by -true
    ft = torch.as_tensor(faces)
    rng = np.random.default_rng(0)
    first = None
    for _ in range(80):  # ~5% of the shift left after 60 steps
        world = base + shift
        rc = Raycaster(world.detach().numpy(), faces)
        loss, n_ok, n = pair_photometric(world, ft, rc, a, b, img_a, img_b, 0, rng, 1e-3)
        assert loss is not None and n_ok > 0.5 * n
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    err = (shift.detach() - true).norm().item()
    assert err < 0.1 * true.norm().item(), (shift, float(loss), first)


@pytest.mark.parametrize("variant", ["code", "vertices"])
def test_lin_method_runs_end_to_end_and_resumes(scene, tmp_path, variant):  # noqa: F811
    src, prior = scene
    work = tmp_path / variant
    args = [src, f"prior_dir={prior}", f"workdir={work}", *FAST, "method=lin", f"lin.variant={variant}",
            "lin.resolution=24", "lin.w_mask=1", "optim.views_per_step=2"]
    r = _cli(*args)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((work / "optim" / "result.json").read_text())
    rep = json.loads((work / "report.json").read_text())
    assert res["method"] == "lin" and res["variant"] == variant and res["used_masks"]
    assert rep["chamfer_x1000"] == pytest.approx(rep["chamfer_acc_x1000"] + rep["chamfer_comp_x1000"])
    log = (work / "optim" / "log.csv").read_text().splitlines()
    assert len(log) == 1 + 6 and "photo" in log[0] and "silhouette" in log[0]
    if variant == "vertices":
        assert res["mesh"] == "optim/mesh_canonical.ply" and (work / "optim" / "mesh_canonical.ply").exists()
    r = _cli(*args)  # done: nothing reruns
    assert r.returncode == 0 and json.loads((work / "optim" / "result.json").read_text()) == res


def test_dist_photometric_alone_runs_without_masks(scene, tmp_path):  # noqa: F811
    src, prior = scene
    work = tmp_path / "p"
    r = _cli(src, f"prior_dir={prior}", f"workdir={work}", *FAST, "observation=photometric",
             "align.source=given", "align.init_file=gt/sim3.json")
    assert r.returncode == 0, r.stderr[-2000:]
    log = (work / "optim" / "log.csv").read_text().splitlines()
    head = log[0].split(",")
    assert "photo" in head and "silhouette" not in head
    photo = [float(row.split(",")[head.index("photo")]) for row in log[1:]]
    assert all(math.isfinite(v) for v in photo) and max(photo) > 0
    rep = json.loads((work / "report.json").read_text())
    assert rep["stages"]["observe"]["masks"] is False and rep["chamfer_x1000"] > 0


def test_lin_resumed_from_a_checkpoint_ends_where_an_uninterrupted_run_does(scene, tmp_path):  # noqa: F811
    src, prior = scene
    args = [src, f"prior_dir={prior}", *FAST, "method=lin", "lin.variant=vertices", "lin.resolution=24", "lin.w_mask=1",
            "optim.views_per_step=2", "optim.iters=8", "optim.ckpt_every=4"]
    ref, work = tmp_path / "ref", tmp_path / "cut"
    assert _cli(*args, f"workdir={ref}").returncode == 0
    assert _cli(*args, f"workdir={work}").returncode == 0
    # As if killed after step 4: the checkpoint before the last, no result, the stage not done.
    (work / "optim" / "ckpt.prev.pt").replace(work / "optim" / "ckpt.pt")
    for f in ("optim/result.json", "optimize.done.json", "export.done.json"):
        (work / f).unlink()
    r = _cli(*args, f"workdir={work}")
    assert r.returncode == 0, r.stderr[-2000:]
    a, b = (json.loads((d / "optim" / "result.json").read_text()) for d in (ref, work))
    assert a["sim3"] == b["sim3"]
    rows = []
    for d in (ref, work):
        with open(d / "optim" / "log.csv") as f:
            rows.append([{k: v for k, v in r.items() if k != "seconds"} for r in csv.DictReader(f)])
    assert len(rows[1]) == 8 and rows[0] == rows[1]  # steps 5-8 again, the same losses
    assert len({r["loss"] for r in rows[1]}) > 1
    va, vb = (trimesh.load(d / "optim" / "mesh_canonical.ply", process=False).vertices for d in (ref, work))
    assert np.abs(va - vb).max() < 1e-9


def test_lin_with_masks_chooses_among_tied_headings_by_its_own_loss(scene, tmp_path):  # noqa: F811
    """DIST's rule for lin_mask (the same start where headings tie): each tied heading fitted a
    few steps of lin's own loss, the lowest kept; without masks align's best is kept, as DIST's
    photometric mode does."""
    from pipeline.stages.optimize import heading_candidates
    src, prior = scene
    base = [src, f"prior_dir={prior}", *FAST, "align.headings=8", "optim.iters=2", "method=lin", "lin.resolution=24",
            "optim.views_per_step=2"]
    work = tmp_path / "mask"
    r = _cli(*base, f"workdir={work}", "lin.w_mask=1")
    assert r.returncode == 0, r.stderr[-2000:]
    tied = heading_candidates(json.loads((work / "init.json").read_text()))
    got = json.loads((work / "optim" / "result.json").read_text())["headings"]
    assert len(tied) >= 2  # a sphere prior: all tie
    assert got["headings_deg"] == [x["heading_deg"] for x in tied]
    assert len(got["loss"]) == len(tied) and got["chosen"] == int(np.argmin(got["loss"]))
    assert len(set(np.round(got["loss"], 9))) == len(tied)
    plain = tmp_path / "plain"
    r = _cli(*base, f"workdir={plain}", "lin.w_mask=0")
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads((plain / "optim" / "result.json").read_text())["headings"] is None
