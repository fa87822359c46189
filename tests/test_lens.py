"""Lens distortion: the simulator's lens against the forward model written out here, the
pipeline's undistortion against a pinhole render of the same scene, COLMAP recovering k1,
and distortion the input states (cameras.json, nerfstudio, COLMAP models) honoured."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pipeline import lens
from pipeline.config import compose as recon_compose
from pipeline.errors import InputError
from pipeline.formats import read_cameras, read_depth, read_image, read_mask
from pipeline.sim.config import SimConfigError, compose
from pipeline.sim.runner import run
from pipeline.stages import ingest, observe, poses

K1 = -0.2  # strong enough that a pixel moves 4 px at the corners of the small views
SCENE = ["scene=handheld", "scene.cameras=given", "scene.trajectory.frames=3",
         "scene.intrinsics.width=160", "scene.intrinsics.height=120", "scene.intrinsics.fx=140"]
LENS = ["scene.effects=[lens_distortion,color,shading,background,mask,depth]",
        f"scene.params.lens_distortion.k1={K1}", "scene.params.lens_distortion.p1=0.004"]
PINHOLE = ["scene.effects=[color,shading,background,mask,depth]"]


def forward(xy: np.ndarray, k1: float, k2: float, p1: float, p2: float) -> np.ndarray:
    """OpenCV's distortion of normalised coordinates [N, 2], written out independently."""
    x, y = xy[:, 0], xy[:, 1]
    r2 = x ** 2 + y ** 2
    g = 1 + k1 * r2 + k2 * r2 ** 2
    return np.stack([x * g + 2 * p1 * x * y + p2 * (r2 + 2 * x ** 2), y * g + p1 * (r2 + 2 * y ** 2) + 2 * p2 * x * y], 1)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """(distorted scene, the same scene through a pinhole lens), a sphere on the table."""
    root = tmp_path_factory.mktemp("lens")
    mesh = root / "sphere.ply"
    trimesh.creation.icosphere(subdivisions=4, radius=0.7).export(mesh)
    out = {}
    for name, extra in (("lens", LENS + ["scene.params.lens_distortion.stated=true"]), ("pinhole", PINHOLE)):
        run(compose([f"out={root / name}", f"shape.mesh={mesh}", *SCENE, *extra]))
        out[name] = root / name
    return out["lens"], out["pinhole"]


def test_model_round_trip_and_colmap_mapping():
    rng = np.random.default_rng(0)
    d = np.array([-0.15, 0.02, 0.001, -0.002, 0.0])
    K = np.array([300.0, 310.0, 160.0, 120.0])
    uv = rng.uniform([0, 0], [320, 240], (500, 2))
    xy = lens.undistort_pixels(uv, K, d)
    assert np.abs(forward(xy, *d[:4]) * K[:2] + K[2:] - uv).max() < 1e-6
    assert np.allclose(lens.distort_points(xy, d), forward(xy, *d[:4]))
    Kc, dc = lens.from_colmap("SIMPLE_RADIAL", [300.0, 160.0, 120.0, -0.1], Path("m"))
    assert Kc.tolist() == [300, 300, 160, 120] and dc.tolist() == [-0.1, 0, 0, 0, 0]
    Kc, dc = lens.from_colmap("OPENCV", [300, 310, 160, 120, -0.15, 0.02, 0.001, -0.002], Path("m"))
    assert Kc.tolist() == K.tolist() and np.allclose(dc, d)
    assert lens.from_colmap("PINHOLE", [1, 2, 3, 4], Path("m"))[1] is None
    assert lens.colmap_params("SIMPLE_RADIAL", K, d) == [305.0, 160.0, 120.0, -0.15]
    with pytest.raises(InputError, match="OPENCV_FISHEYE is not supported"):
        lens.from_colmap("OPENCV_FISHEYE", [1] * 8, Path("m"))


def test_simulated_lens_follows_the_forward_model(scenes):
    """Each pinhole pixel q, pushed through the forward model, lands on the distorted pixel
    that sees the same surface: same mask value, same z-depth."""
    distorted, pinhole = scenes
    cams = read_cameras(pinhole / "gt" / "cameras.json")
    gt = read_cameras(distorted / "gt" / "cameras.json")
    assert np.allclose(gt.distortion, [K1, 0, 0.004, 0, 0]) and np.allclose(gt.K, cams.K)
    fx, fy, cx, cy = cams.K
    H, W = cams.height, cams.width
    v, u = np.mgrid[0:H, 0:W] + 0.5
    xy = np.stack([(u.ravel() - cx) / fx, (v.ravel() - cy) / fy], 1)
    p = forward(xy, K1, 0, 0.004, 0) * [fx, fy] + [cx, cy]
    inside = (p[:, 0] >= 0) & (p[:, 0] < W) & (p[:, 1] >= 0) & (p[:, 1] < H)
    ij = np.floor(p[inside]).astype(int)
    moved = 0
    for name in cams.names:
        m0, m1 = (read_mask(d / "masks" / f"{name}.png") > 0 for d in (pinhole, distorted))
        z0, z1 = (read_depth(d / "depth" / f"{name}.png") for d in (pinhole, distorted))
        # Away from the silhouette (2 px), where a sub-pixel offset cannot change the answer.
        import cv2
        edge = cv2.dilate(m0.astype(np.uint8), np.ones((5, 5))) != cv2.erode(m0.astype(np.uint8), np.ones((5, 5)))
        keep = ~edge.ravel()[inside]
        a, b = m0.ravel()[inside][keep], m1[ij[keep, 1], ij[keep, 0]]
        assert (a == b).all()
        both = a & b
        za, zb = z0.ravel()[inside][keep][both], z1[ij[keep, 1], ij[keep, 0]][both]
        assert np.median(np.abs(za - zb) / za) < 0.005
        moved += int((m0 != m1).sum())
    assert moved > 100  # the lens is not a no-op


def test_lens_effect_must_come_first(tmp_path):
    with pytest.raises(SimConfigError, match="'lens_distortion' must come first"):
        run(compose([f"out={tmp_path}", *SCENE, "scene.effects=[mask,lens_distortion]"]))


def _front(src: Path, wd: Path, *overrides: str):
    cfg = recon_compose("recon", [f"input={src}", f"workdir={wd}", *overrides])
    for stage in (ingest, poses, observe):
        stage.run(cfg, wd)
    return observe.observations(wd)


def iou(a, b) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_stated_distortion_is_undistorted_once(scenes, tmp_path):
    """Frames, masks and depth of the distorted scene, undistorted, match the pinhole render."""
    distorted, pinhole = scenes
    m1, d1 = _front(distorted, tmp_path / "lens")
    m0, d0 = _front(pinhole, tmp_path / "pinhole")
    cams = read_cameras(tmp_path / "lens" / "cameras.json")
    assert np.allclose(cams.distortion, [K1, 0, 0.004, 0, 0])
    assert read_cameras(tmp_path / "pinhole" / "cameras.json").distortion is None
    assert not (tmp_path / "pinhole" / "frames_undistorted").exists()
    raw = np.stack([read_mask(distorted / "masks" / f"{n}.png") > 0 for n in cams.names])
    for a, b, r in zip(m1, m0, raw):
        assert iou(a, b) > 0.98 and iou(a, b) > iou(r, b) + 0.01
    v = (d1 > 0) & (d0 > 0)
    assert np.median(np.abs(d1[v] - d0[v]) / d0[v]) < 0.003
    name = cams.names[1]
    und = read_image(tmp_path / "lens" / "frames_undistorted" / f"{name}.png").astype(float)
    ref = read_image(tmp_path / "pinhole" / "frames" / f"{name}.png").astype(float)
    src = read_image(tmp_path / "lens" / "frames" / f"{name}.png").astype(float)
    assert np.abs(und - ref).mean() < 0.4 * np.abs(src - ref).mean()


def test_undistorted_at_the_source_size_then_downsized(scenes, tmp_path):
    """Frames and masks downsized by ingest (160x120 -> 80x60) are undistorted at the size
    they come in and then downsized, as the pinhole scene's are: closer to the pinhole
    scene's than undistorting the downsized ones (the route before session 25, naive here),
    whose resampling at the small size shaves the outline and blurs the frames."""
    distorted, pinhole = scenes
    small = ["ingest.max_side=80"]
    m1, _ = _front(distorted, tmp_path / "lens", *small)
    m0, _ = _front(pinhole, tmp_path / "pinhole", *small)
    cams = read_cameras(tmp_path / "lens" / "cameras.json")
    assert (cams.width, cams.height) == (80, 60)
    maps = lens.undistort_maps(cams.K, cams.distortion, (80, 60))
    import cv2

    naive_iou, new_iou = [], []
    for name, a, b in zip(cams.names, m1, m0):
        src = cv2.resize(read_mask(distorted / "masks" / f"{name}.png").astype(np.uint8), (80, 60),
                         interpolation=cv2.INTER_NEAREST)
        naive_iou.append(iou(lens.undistort(src, maps, "mask"), b))
        new_iou.append(iou(a, b))
    # The pixels that disagree with the pinhole masks: 0.8% naively, 0.5% now.
    assert 1 - np.mean(new_iou) < 0.7 * (1 - np.mean(naive_iou)) and min(new_iou) > 0.99
    name = cams.names[1]
    und = read_image(tmp_path / "lens" / "frames_undistorted" / f"{name}.png").astype(float)
    ref = read_image(tmp_path / "pinhole" / "frames" / f"{name}.png").astype(float)
    naive = lens.undistort(read_image(tmp_path / "lens" / "frames" / f"{name}.png"), maps, "image").astype(float)
    assert und.shape == ref.shape == (60, 80, 3)
    assert np.abs(und - ref).mean() < 0.8 * np.abs(naive - ref).mean()


def test_nerfstudio_and_cameras_json_distortion(scenes, tmp_path):
    distorted, _ = scenes
    ns = tmp_path / "ns"
    shutil.copytree(distorted, ns)
    cams = read_cameras(ns / "cameras.json")
    (ns / "cameras.json").unlink()
    frames = []
    for name, R, t in zip(cams.names, cams.R, cams.t):
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = R.T, -R.T @ t
        c2w[:3, 1:3] *= -1  # OpenCV -> OpenGL axes
        frames.append({"file_path": f"images/{name}.png", "transform_matrix": c2w.tolist()})
    fx, fy, cx, cy = cams.K
    doc = {"fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "k1": K1, "p1": 0.004, "frames": frames}
    (ns / "transforms.json").write_text(json.dumps(doc))
    _front(ns, tmp_path / "w_ns")
    got = read_cameras(tmp_path / "w_ns" / "cameras.json")
    assert got.source == "nerfstudio" and np.allclose(got.distortion, [K1, 0, 0.004, 0, 0])
    assert np.allclose(got.R, cams.R, atol=1e-9)
    frames[0]["k1"] = -0.1
    (ns / "transforms.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="per-frame distortion is not supported"):
        _front(ns, tmp_path / "w_ns2")
    bad = json.loads((distorted / "cameras.json").read_text())
    bad["distortion"] = [0.1, 0.2]
    (ns / "transforms.json").unlink()
    (ns / "cameras.json").write_text(json.dumps(bad))
    with pytest.raises(InputError, match=r"'distortion' must be OpenCV's \[k1, k2, p1, p2\]"):
        _front(ns, tmp_path / "w_bad")


def test_colmap_estimates_k1(tmp_path):
    """COLMAP with poses.camera_model=simple_radial recovers the simulator's k1 from the
    frames alone (the intrinsics given, as the handheld preset does), and undistorts."""
    scene = tmp_path / "scene"
    run(compose([f"out={scene}", "scene=handheld", "shape.category=chair", "shape.seed=0", "shape.resolution=96",
                 "scene.trajectory.frames=16", "scene.effects=[lens_distortion,color,shading,background,mask]",
                 "scene.params.lens_distortion.k1=-0.15"]))
    assert "distortion" not in json.loads((scene / "cameras.json").read_text())
    cfg = recon_compose("recon", [f"input={scene}", f"workdir={tmp_path / 'w'}", "poses.camera_model=simple_radial"])
    for stage in (ingest, poses):
        stage.run(cfg, tmp_path / "w")
    got = read_cameras(tmp_path / "w" / "cameras.json")
    assert got.source == "colmap" and len(got.names) >= 15
    assert abs(got.distortion[0] + 0.15) < 0.015 and np.abs(got.distortion[1:]).max() == 0
    assert len(list((tmp_path / "w" / "frames_undistorted").glob("*.png"))) == 16
