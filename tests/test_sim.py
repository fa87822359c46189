"""Scene simulator: determinism, each effect changes only what it names, undeclared effects
never run, depth against closed forms, camera files round-trip, the CLI's errors, and
COLMAP registering the handheld preset."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh

import dist_core as dc
from pipeline.sim import effects
from pipeline.sim.config import SimConfigError, compose, sim_config
from pipeline.sim.effects.depth_sparsity import keep_count
from pipeline import formats
from pipeline.formats import read_depth
from pipeline.sim.runner import run
from pipeline.sim.shapes import canonical, shape_mesh
from pipeline.sim.trajectories import trajectory_config

ROOT = Path(__file__).resolve().parents[1]
DIST_SIM = Path(sys.executable).parent / "dist-sim"
PRESETS = sorted(p.stem for p in (ROOT / "configs" / "scene").glob("*.yaml"))

SMALL = ["scene=handheld", "scene.cameras=given", "scene.trajectory.frames=3",
         "scene.intrinsics.width=80", "scene.intrinsics.height=60", "scene.intrinsics.fx=70"]


def read_cameras(path):
    """(Camera in float64 or None without poses, frame names, shared K as a list)."""
    cf = formats.read_cameras(path)
    return (cf.camera() if cf.posed else None), cf.names, cf.K.tolist()


@pytest.fixture(scope="module")
def sphere_mesh(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("mesh") / "sphere.ply"
    trimesh.creation.icosphere(subdivisions=4, radius=0.7).export(path)
    return path


def simulate(out: Path, *overrides: str) -> dict:
    return run(compose([f"out={out}", *overrides]))


def outputs(d: Path) -> dict[str, bytes]:
    """Every file the simulator wrote except meta.json (it holds timings), by path."""
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*"))
            if p.is_file() and p.name != "meta.json"}


def with_effects(names: list[str]) -> str:
    return f"scene.effects=[{','.join(names)}]"


# --- configs -------------------------------------------------------------------------------

@pytest.mark.parametrize("preset", PRESETS)
def test_presets_compose_and_plan(preset, tmp_path):
    sim = sim_config(compose([f"scene={preset}", f"out={tmp_path}"]))
    trajectory_config(sim.scene.trajectory)
    assert [n for n, _ in effects.plan(sim.scene)] == sim.scene.effects


def test_config_mistakes_are_one_line_errors(tmp_path):
    bad = [
        ["scene.effects=[shading]"],  # no image before it
        ["scene.effects=[mask,depth,pose_noise]", "scene.cameras=intrinsics"],  # no poses to perturb
        ["scene.effects=[sharpen]"],
        ["scene.params.depth_sparsity.keep=150%", "scene.effects=[depth,depth_sparsity]"],
        ["scene.params.color.mode=plaid", "scene.effects=[color]"],
    ]
    for overrides in bad:
        with pytest.raises(SimConfigError) as err:
            simulate(tmp_path, *SMALL, *overrides)
        assert "\n" not in str(err.value)
    assert not (tmp_path / "meta.json").exists()


def test_keep_count():
    assert keep_count("dense", 1000) == 1000
    assert keep_count("50%", 1001) == 500 and keep_count("10%", 1000) == 100
    assert keep_count(100, 1000) == 100 and keep_count(100, 40) == 40


# --- shapes and cameras -------------------------------------------------------------------

def test_canonical_normalisation():
    v = np.random.default_rng(0).normal(size=(500, 3)) * [3.0, 1.0, 0.5] + [5.0, -2.0, 1.0]
    c = canonical(v)
    np.testing.assert_allclose((c.min(0) + c.max(0)) / 2, 0.0, atol=1e-12)
    assert np.linalg.norm(c, axis=1).max() == pytest.approx(1 / 1.03)


def test_procedural_shapes_are_seeded():
    cfg = sim_config(compose(["out=x", "shape.category=chair", "shape.seed=1", "shape.resolution=40"])).shape
    a, b = shape_mesh(cfg), shape_mesh(cfg)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[2:] == ("chair", 1)
    cfg.seed = 2
    other = shape_mesh(cfg)[0]
    assert other.shape != a[0].shape or not np.allclose(other, a[0])
    assert np.linalg.norm(a[0], axis=1).max() == pytest.approx(1 / 1.03)


def test_pmo_orbit(tmp_path, sphere_mesh):
    meta = simulate(tmp_path, "scene=pmo", f"shape.mesh={sphere_mesh}", "scene.effects=[mask]")
    assert meta["frames"] == 72 and (meta["width"], meta["height"]) == (224, 224)
    cams, names, K = read_cameras(tmp_path / "cameras.json")
    assert K == [245.0, 245.0, 112.0, 112.0]
    offset = cams.centers.numpy()  # the object sits at the origin
    np.testing.assert_allclose(np.linalg.norm(offset, axis=1), 2.5, atol=1e-9)
    elevations = np.rad2deg(np.arcsin(offset[:, 1] / 2.5)).round(6)
    assert sorted(set(elevations)) == [15.0, 30.0, 45.0]


def test_handheld_walk_is_smooth_with_roll(tmp_path, sphere_mesh):
    simulate(tmp_path, "scene=handheld", f"shape.mesh={sphere_mesh}", "scene.effects=[mask]",
             "scene.trajectory.frames=30")
    cams, _, _ = read_cameras(tmp_path / "gt" / "cameras.json")
    steps = np.linalg.norm(np.diff(cams.centers.numpy(), axis=0), axis=1)
    assert steps.max() < 3 * np.median(steps)  # no jumps
    # Image x axis (first row of R) leaves the horizontal plane only through roll.
    roll = np.rad2deg(np.arcsin(cams.R[:, 0, 1].numpy()))
    assert 0.5 < np.abs(roll).max() < 10


# --- the runner: what runs, what is written -----------------------------------------------

def test_deterministic_for_a_seed(tmp_path):
    args = [*SMALL, "shape.category=table", "shape.seed=3", "shape.resolution=40",
            with_effects(["color", "shading", "background", "exposure", "mask", "mask_noise", "depth",
                          "depth_noise"])]
    simulate(tmp_path / "a", *args)
    simulate(tmp_path / "b", *args)
    a, b = outputs(tmp_path / "a"), outputs(tmp_path / "b")
    assert a.keys() == b.keys() and all(a[k] == b[k] for k in a)
    simulate(tmp_path / "c", *args, "scene.seed=1")
    c = outputs(tmp_path / "c")
    assert c["depth/000000.png"] != a["depth/000000.png"]  # other noise
    assert c["gt/mesh_canonical.ply"] == a["gt/mesh_canonical.ply"]  # same shape


def spy_registry(monkeypatch) -> dict[str, int]:
    calls = {name: 0 for name in effects.REGISTRY}
    for name, e in list(effects.REGISTRY.items()):
        def counted(seq, cfg, rng, _apply=e.apply, _name=name):
            calls[_name] += 1
            return _apply(seq, cfg, rng)
        monkeypatch.setitem(effects.REGISTRY, name, effects.Effect(name, counted, e.config, e.needs, e.makes))
    return calls


def test_depth_only_scene_renders_no_colour(tmp_path, monkeypatch, sphere_mesh):
    calls = spy_registry(monkeypatch)
    meta = simulate(tmp_path, "scene=sparse_depth", f"shape.mesh={sphere_mesh}")
    listed = ["mask", "depth", "depth_sparsity"]
    assert {n for n, c in calls.items() if c} == set(listed) and all(calls[n] == 1 for n in listed)
    assert list(meta["effects"]) == listed and all(v["seconds"] >= 0 for v in meta["effects"].values())
    assert sorted(p.name for p in tmp_path.iterdir()) == \
        ["cameras.json", "depth", "gt", "masks", "meta.json"]
    assert json.loads((tmp_path / "meta.json").read_text())["effects"].keys() == set(listed)


def test_rerun_leaves_no_stale_outputs(tmp_path, sphere_mesh):
    simulate(tmp_path, *SMALL, f"shape.mesh={sphere_mesh}", with_effects(BASE))
    simulate(tmp_path, *SMALL, f"shape.mesh={sphere_mesh}", "scene.effects=[depth]")
    assert not (tmp_path / "images").exists() and not (tmp_path / "masks").exists()


# Each effect added to the base scene changes exactly these outputs; image effects go
# right after color, the others at the end.
BASE = ["color", "mask", "depth"]
CHANGES = {
    "shading": {"images"},
    "background": {"images"},
    "motion_blur": {"images"},
    "exposure": {"images"},
    "mask_noise": {"masks"},
    "depth_noise": {"depth"},
    "depth_sparsity": {"depth"},
    "pose_noise": {"cameras.json"},
}


@pytest.fixture(scope="module")
def base_scene(tmp_path_factory, sphere_mesh):
    out = tmp_path_factory.mktemp("base")
    simulate(out, *SMALL, f"shape.mesh={sphere_mesh}", with_effects(BASE))
    return outputs(out)


@pytest.mark.parametrize("effect", sorted(CHANGES))
def test_effect_changes_only_what_it_names(effect, base_scene, tmp_path, sphere_mesh):
    image_effect = CHANGES[effect] == {"images"}
    listed = ["color", effect, "mask", "depth"] if image_effect else BASE + [effect]
    meta = simulate(tmp_path, *SMALL, f"shape.mesh={sphere_mesh}", with_effects(listed),
                    "scene.params.mask_noise.max_px=3", "scene.params.depth_sparsity.keep=50%")
    assert list(meta["effects"]) == listed
    now = outputs(tmp_path)
    assert now.keys() == base_scene.keys()
    differs = {k.split("/")[0] for k in base_scene if now[k] != base_scene[k]}
    assert differs == CHANGES[effect], f"{effect} changed {differs}"


def test_video_replaces_images(tmp_path, base_scene, sphere_mesh):
    base = base_scene
    simulate(tmp_path, *SMALL, f"shape.mesh={sphere_mesh}", with_effects(["color", "mask", "depth", "video"]))
    now = outputs(tmp_path)
    assert not (tmp_path / "images").exists()
    cap = cv2.VideoCapture(str(tmp_path / "video.mp4"))
    count = 0
    while cap.read()[0]:
        count += 1
    assert count == 3
    assert {k for k in now if k.startswith("masks")} == {k for k in base if k.startswith("masks")}
    assert all(now[k] == base[k] for k in now if k.startswith(("masks", "depth", "gt", "cameras")))


# --- ground truth ---------------------------------------------------------------------------

def test_depth_matches_closed_form_sphere(tmp_path, sphere_mesh):
    overrides = ["scene=sparse_depth", f"shape.mesh={sphere_mesh}", "scene.params.depth_sparsity.keep=dense",
                 "scene.placement.scale=0.8", "scene.placement.translation=[0.1,0.2,-0.3]"]
    simulate(tmp_path, *overrides)
    sim3 = json.loads((tmp_path / "gt" / "sim3.json").read_text())
    # The icosphere's vertices lie on the sphere: canonical radius 1 / 1.03.
    radius = sim3["scale"] / 1.03
    cams, _, _ = read_cameras(tmp_path / "cameras.json")
    o, d, dz = cams.rays()
    with torch.no_grad():
        t = dc.analytic.Sphere(radius, sim3["t"]).to(torch.float64).intersect(o[0], d[0])
    truth = torch.where(torch.isfinite(t), t * dz[0], torch.zeros_like(t)).reshape(cams.size).numpy()
    depth = read_depth(tmp_path / "depth" / "000000.png")
    both = (depth > 0) & (truth > 0)
    assert both.sum() > 5000
    # The mesh's flat triangles sit inside the sphere by at most the sagitta of their
    # circumcircle, seen 1/cos(incidence) longer along the ray; PNG millimetres add 0.5 mm.
    mesh = trimesh.load(tmp_path / "gt" / "mesh_canonical.ply", process=False)
    edge = np.linalg.norm(np.diff(mesh.vertices[mesh.edges], axis=1)[:, 0], axis=1).max() * sim3["scale"]
    sagitta = radius * (1 - np.cos(1.1 * edge / np.sqrt(3) / radius))
    with torch.no_grad():
        p = o[0] + t.clamp(max=1e9)[:, None] * d[0]
        cos = -((p - torch.tensor(sim3["t"], dtype=p.dtype)) / radius * d[0]).sum(-1)
    cos = cos.reshape(cams.size).numpy()
    facing = both & (cos > 0.2)
    err = (depth - truth)[facing]
    assert facing.sum() > 0.9 * both.sum()
    assert (err > -0.6e-3).all() and (err < sagitta / cos[facing] + 0.6e-3).all()
    # Silhouettes agree away from the boundary.
    assert ((depth > 0) != (truth > 0)).sum() < 0.02 * both.sum()
    mask = cv2.imread(str(tmp_path / "masks" / "000000.png"), cv2.IMREAD_GRAYSCALE) > 0
    np.testing.assert_array_equal(mask, depth > 0)


def test_masks_match_depth_and_sparsity_is_exact(tmp_path, sphere_mesh):
    simulate(tmp_path / "n", *SMALL, f"shape.mesh={sphere_mesh}",
             with_effects(["mask", "depth", "depth_noise"]), "scene.params.depth.format=npy")
    for f in sorted((tmp_path / "n" / "masks").iterdir()):
        mask = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) > 0
        np.testing.assert_array_equal(mask, read_depth(tmp_path / "n" / "depth" / f"{f.stem}.npy") > 0)
    for keep, expect in (("37", lambda n: 37), ("25%", lambda n: round(0.25 * n))):
        out = tmp_path / keep.replace("%", "pc")
        meta = simulate(out, *SMALL, f"shape.mesh={sphere_mesh}",
                        with_effects(["mask", "depth", "depth_sparsity"]), f"scene.params.depth_sparsity.keep={keep}")
        for k, f in enumerate(sorted((out / "masks").iterdir())):
            valid = int((cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) > 0).sum())
            kept = int((read_depth(out / "depth" / f.name) > 0).sum())
            assert kept == expect(valid) == meta["effects"]["depth_sparsity"]["kept"][k]


def test_cameras_and_gt_round_trip(tmp_path, sphere_mesh):
    simulate(tmp_path / "given", *SMALL, f"shape.mesh={sphere_mesh}", "scene.effects=[mask]",
             "scene.placement.yaw_deg=30", "scene.placement.scale=0.9")
    d = tmp_path / "given"
    cams, names, K = read_cameras(d / "cameras.json")
    true, true_names, _ = read_cameras(d / "gt" / "cameras.json")
    assert names == true_names == ["000000", "000001", "000002"]
    torch.testing.assert_close(cams.R, true.R, rtol=0, atol=0)
    torch.testing.assert_close(cams.t, true.t, rtol=0, atol=0)
    # Canonical mesh -> sim3 -> true cameras lands on the masks: the truth is consistent.
    sim3 = json.loads((d / "gt" / "sim3.json").read_text())
    mesh = trimesh.load(d / "gt" / "mesh_canonical.ply", process=False)
    world = sim3["scale"] * np.asarray(mesh.vertices) @ np.asarray(sim3["R"]).T + np.asarray(sim3["t"])
    uv, z = true.project(torch.as_tensor(world)[None].expand(true.B, -1, -1))
    for i, name in enumerate(names):
        mask = cv2.imread(str(d / "masks" / f"{name}.png"), cv2.IMREAD_GRAYSCALE) > 0
        mask = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        u, v = uv[i, :, 0].long().clamp(0, 79), uv[i, :, 1].long().clamp(0, 59)
        assert mask[v.numpy(), u.numpy()].mean() > 0.99 and (z[i] > 0).all()

    simulate(tmp_path / "intr", *SMALL, f"shape.mesh={sphere_mesh}", "scene.effects=[mask]", "scene.cameras=intrinsics")
    doc = json.loads((tmp_path / "intr" / "cameras.json").read_text())
    assert "frames" not in doc and doc["K"] == [70.0, 70.0, 40.0, 30.0]
    simulate(tmp_path / "hidden", *SMALL, f"shape.mesh={sphere_mesh}", "scene.effects=[mask]", "scene.cameras=hidden")
    assert not (tmp_path / "hidden" / "cameras.json").exists()
    assert (tmp_path / "hidden" / "gt" / "cameras.json").exists()


def test_pose_noise_keeps_truth_in_gt(tmp_path, sphere_mesh):
    simulate(tmp_path, *SMALL, f"shape.mesh={sphere_mesh}", "scene.effects=[mask,pose_noise]",
             "scene.params.pose_noise.rotation_deg=2.0", "scene.params.pose_noise.translation=0.05")
    noisy, _, _ = read_cameras(tmp_path / "cameras.json")
    true, _, _ = read_cameras(tmp_path / "gt" / "cameras.json")
    angle = torch.rad2deg(dc.so3_log(noisy.R @ true.R.transpose(1, 2)).norm(dim=-1))
    assert (angle > 0).all() and (angle < 10).all()


# --- the command line -------------------------------------------------------------------

def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(DIST_SIM), *args], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "HYDRA_FULL_ERROR": "0"})


@pytest.mark.parametrize("problem", ["missing", "corrupt"])
def test_cli_bad_mesh_exits_2_with_one_line(problem, tmp_path):
    path = tmp_path / "nothing.obj"
    if problem == "corrupt":
        path = tmp_path / "broken.ply"
        path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99\n\x00\x01garbage")
    proc = run_cli(f"out={tmp_path / 'out'}", f"shape.mesh={path}", "scene=sparse_depth")
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and str(path) in lines[0] and "Traceback" not in proc.stderr


def test_cli_writes_a_scene(tmp_path, sphere_mesh):
    proc = run_cli(f"out={tmp_path}", f"shape.mesh={sphere_mesh}", *SMALL[1:], "scene=demo")
    assert proc.returncode == 0, proc.stderr
    meta = json.loads((tmp_path / "meta.json").read_text())
    assert meta["scene"] == "demo" and meta["config"]["scene"]["trajectory"]["frames"] == 3
    assert len(list((tmp_path / "images").iterdir())) == 3


# --- COLMAP ---------------------------------------------------------------------------------

def colmap_model(video_dir: Path, work: Path):
    """pycolmap SfM with the known pinhole camera -> (largest model or None, image count)."""
    import pycolmap

    K = json.loads((video_dir / "cameras.json").read_text())["K"]
    images = video_dir / "images"
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    # A known focal length: with it unknown, pycolmap 4.2.1 crashed here (in poselib).
    reader = pycolmap.ImageReaderOptions(camera_model="PINHOLE", camera_params=",".join(map(str, K)))
    pycolmap.extract_features(db, images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader)
    pycolmap.match_exhaustive(db)
    options = pycolmap.IncrementalPipelineOptions(ba_refine_focal_length=False, ba_refine_extra_params=False)
    models = pycolmap.incremental_mapping(db, images, work / "sparse", options=options)
    best = max(models.values(), key=lambda m: m.num_reg_images(), default=None)
    return best, len(list(images.iterdir()))


def similarity_residuals(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Distances [N] after the least-squares similarity src [N, 3] -> dst (Umeyama)."""
    ms, md = src.mean(0), dst.mean(0)
    U, S, Vt = np.linalg.svd((dst - md).T @ (src - ms))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = (S * np.diag(D)).sum() / ((src - ms) ** 2).sum()
    return np.linalg.norm(s * (src - ms) @ R.T + md - dst, axis=1)


def test_handheld_registers_with_colmap(tmp_path):
    scene = tmp_path / "scene"
    simulate(scene, "scene=handheld", "shape.category=chair", "shape.seed=0", "shape.resolution=96",
             "scene.trajectory.frames=16")
    model, total = colmap_model(scene, tmp_path / "colmap")
    assert total == 16 and model is not None and model.num_reg_images() >= 0.9 * total
    # The images agree with the true cameras: COLMAP's centres match them up to a similarity.
    true, names, _ = read_cameras(scene / "gt" / "cameras.json")
    images = list(model.images.values())
    found = np.array([np.asarray(im.projection_center()) for im in images])
    truth = true.centers.numpy()[[names.index(Path(im.name).stem) for im in images]]
    assert similarity_residuals(found, truth).max() < 0.01 * np.linalg.norm(truth - truth.mean(0), axis=1).mean()


def test_shipped_demo(tmp_path):
    demo = ROOT / "examples" / "demo"
    size = sum(p.stat().st_size for p in demo.rglob("*") if p.is_file())
    assert size <= 5 * 2**20
    meta = json.loads((demo / "meta.json").read_text())
    assert meta["category"] == "chair" and meta["cameras"] == "intrinsics"
    assert "frames" not in json.loads((demo / "cameras.json").read_text())
    stems = lambda sub: sorted(p.stem for p in (demo / sub).iterdir())  # noqa: E731
    assert stems("images") == stems("masks") and len(stems("images")) == meta["frames"]
    for name in ("mesh_canonical.ply", "sim3.json", "cameras.json"):
        assert (demo / "gt" / name).is_file()
