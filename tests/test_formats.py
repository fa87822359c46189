"""pipeline.formats: every file crossing a stage boundary round-trips, and bad files are one
InputError naming the file."""
import json

import numpy as np
import pytest
import torch

import dist_core as dc
from pipeline import formats
from pipeline.errors import InputError


def _cams(B=3, shared=True):
    eyes = [[2.0 * np.cos(a), 0.5, 2.0 * np.sin(a)] for a in np.linspace(0, 2, B)]
    cams = dc.Camera.look_at(eyes, [0, 0, 0], [0, 1, 0], (100.0, 101.0, 40.0, 30.0), (60, 80)).to(dtype=torch.float64)
    if not shared:
        cams.K[1, 0] = 120.0
    return cams


@pytest.mark.parametrize("shared", [True, False])
def test_cameras_round_trip(tmp_path, shared):
    cams = _cams(shared=shared)
    names = ["a", "b", "c"]
    formats.write_cameras(tmp_path / "cameras.json", cams, names, source="given")
    doc = json.loads((tmp_path / "cameras.json").read_text())
    assert ("K" in doc["frames"][1]) == (not shared)  # a frame's own K only where it differs
    cf = formats.read_cameras(tmp_path / "cameras.json")
    assert cf.names == names and cf.source == "given" and (cf.width, cf.height) == (80, 60)
    back = cf.camera()
    for a, b in ((back.K, cams.K), (back.R, cams.R), (back.t, cams.t)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_intrinsics_only(tmp_path):
    formats.write_cameras(tmp_path / "c.json", _cams(), None)
    cf = formats.read_cameras(tmp_path / "c.json")
    assert not cf.posed and cf.K.tolist() == [100.0, 101.0, 40.0, 30.0]
    (tmp_path / formats.CAMERAS).write_text((tmp_path / "c.json").read_text())
    with pytest.raises(InputError, match="has no poses"):
        formats.stage_cameras(tmp_path)


def _bad(tmp_path, edit):
    formats.write_cameras(tmp_path / "cameras.json", _cams(), ["a", "b", "c"])
    doc = json.loads((tmp_path / "cameras.json").read_text())
    edit(doc)
    (tmp_path / "cameras.json").write_text(json.dumps(doc))
    with pytest.raises(InputError) as e:
        formats.read_cameras(tmp_path / "cameras.json", known={"a", "b", "c"})
    msg = str(e.value)
    assert str(tmp_path / "cameras.json") in msg and "\n" not in msg
    return msg


def test_bad_cameras_are_one_line_errors(tmp_path):
    assert "K" in _bad(tmp_path, lambda d: d.update(K="abc"))
    assert "R of frame b" in _bad(tmp_path, lambda d: d["frames"][1].update(R=[[1, 0], [0, 1, 0], [0, 0, 1]]))
    assert "not a rotation" in _bad(tmp_path, lambda d: d["frames"][0].update(R=np.diag([1.0, 1.0, -1.0]).tolist()))
    assert "fx, fy must be positive" in _bad(tmp_path, lambda d: d["frames"][2].update(K=[-100, 100, 40, 30]))
    assert "'zz'" in _bad(tmp_path, lambda d: d["frames"][0].update(name="zz"))
    assert "twice" in _bad(tmp_path, lambda d: d["frames"][1].update(name="a"))
    assert "positive" in _bad(tmp_path, lambda d: d.update(width=0))
    (tmp_path / "cameras.json").write_text("{not json")
    with pytest.raises(InputError, match="malformed JSON"):
        formats.read_cameras(tmp_path / "cameras.json")


def test_refined_cameras_win_where_optimize_wrote_them(tmp_path):
    cams = _cams()
    formats.write_cameras(tmp_path / formats.CAMERAS, cams, ["a", "b", "c"])
    moved = dc.Camera(cams.K, cams.R, cams.t + 0.01, cams.size)
    assert torch.equal(formats.stage_cameras(tmp_path, refined=True)[0].t, cams.t)  # none refined yet
    formats.write_cameras(tmp_path / formats.REFINED_CAMERAS, moved, ["a", "b", "c"])
    assert torch.equal(formats.stage_cameras(tmp_path, refined=True)[0].t, moved.t)
    assert torch.equal(formats.stage_cameras(tmp_path)[0].t, cams.t)  # optimize starts from the unrefined


def test_similarity_and_fit_round_trip(tmp_path):
    R = dc.so3_exp(torch.tensor([0.1, -0.4, 0.2], dtype=torch.float64)).numpy()
    sim = formats.Similarity(1.7, R, np.array([0.1, 0.2, -0.3]))
    formats.write_similarity(tmp_path / "sim3.json", sim)
    back = formats.read_similarity(tmp_path / "sim3.json")
    assert back.scale == 1.7 and np.array_equal(back.R, R) and np.array_equal(back.t, sim.t)
    s3 = back.sim3()
    x = torch.randn(5, 3)
    np.testing.assert_allclose(s3.apply(x).numpy(), (1.7 * x.double().numpy() @ R.T + sim.t), atol=1e-5)
    code = torch.randn(8)
    formats.write_init(tmp_path, code, sim, best_iou=0.5)
    fit = formats.read_init(tmp_path)
    assert torch.equal(fit.code, code) and fit.doc["best_iou"] == 0.5 and fit.sim.scale == 1.7
    doc = json.loads((tmp_path / "init.json").read_text())
    doc["sim3"]["scale"] = -1
    (tmp_path / "init.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match="scale must be positive"):
        formats.read_init(tmp_path)


def test_masks_and_depth_round_trip(tmp_path):
    m = np.zeros((6, 9), bool)
    m[2:4, 3:7] = True
    formats.write_mask(tmp_path / "m.png", m)
    assert np.array_equal(formats.read_mask(tmp_path / "m.png"), m)
    d = np.where(m, 1.2345, 0.0).astype(np.float32)
    formats.write_depth(tmp_path / "d.png", d)
    np.testing.assert_allclose(formats.read_depth(tmp_path / "d.png"), d, atol=5e-4)  # millimetres
    formats.write_depth(tmp_path / "d.npy", d)
    assert np.array_equal(formats.read_depth(tmp_path / "d.npy"), d)
    np.save(tmp_path / "bad.npy", -d)
    with pytest.raises(InputError, match="negative depth"):
        formats.read_depth(tmp_path / "bad.npy")
    formats.write_observations(tmp_path, m[None], None)
    masks, depth = formats.read_observations(tmp_path)
    assert np.array_equal(masks, m[None]) and depth is None


def test_jpeg_masks_are_thresholded_at_half_range(tmp_path):
    """JPEG noise makes black background near the object grey; > 0 would grow the mask."""
    import cv2

    m = np.zeros((120, 160), np.uint8)
    m[30:90, 40:110] = 255
    cv2.imwrite(str(tmp_path / "m.jpg"), m, [cv2.IMWRITE_JPEG_QUALITY, 75])
    raw = cv2.imread(str(tmp_path / "m.jpg"), cv2.IMREAD_UNCHANGED)
    assert (raw > 0).sum() > 1.02 * (m > 0).sum()  # the noise this guards against
    got = formats.read_mask(tmp_path / "m.jpg")
    assert abs(int(got.sum()) - int((m > 0).sum())) <= 0.01 * (m > 0).sum()


def test_vertex_colours_come_from_the_frames_that_see_each_vertex(tmp_path):
    """A camera at the origin looking along +z at a small square in front of a larger one:
    vertices take the colour of the image half they project to; the larger square's centre,
    hidden by the small one, stays grey."""
    import cv2

    from pipeline.stages.export import vertex_colours
    from pipeline.stages.lin import Raycaster

    img = np.zeros((64, 64, 3), np.uint8)
    img[:, :32] = (0, 0, 255)  # BGR: the left half red
    img[:, 32:] = (255, 0, 0)  # the right half blue
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "a.png"), img)
    front = [[-0.2, -0.2, 2.0], [0.2, -0.2, 2.0], [0.2, 0.2, 2.0], [-0.2, 0.2, 2.0]]
    back = [[-0.4, -0.4, 3.0], [0.4, -0.4, 3.0], [0.4, 0.4, 3.0], [-0.4, 0.4, 3.0], [0.0, 0.0, 3.0]]
    verts = np.array(front + back)
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 8], [5, 6, 8], [6, 7, 8], [7, 4, 8]])
    cams = dc.Camera(torch.tensor([[50.0, 50.0, 32.0, 32.0]]), torch.eye(3)[None], torch.zeros(1, 3), (64, 64))
    rgb = vertex_colours(verts, Raycaster(verts, faces), cams, ["a"], tmp_path, views=1)
    left = verts[:, 0] < 0
    assert (rgb[:8][left[:8]] == [255, 0, 0]).all() and (rgb[:8][~left[:8]] == [0, 0, 255]).all()
    assert (rgb[8] == 128).all()  # hidden behind the small square


def test_vertex_colours_of_a_mesh_with_more_vertices_than_remap_takes_in_one_map(tmp_path):
    """40000 vertices (remap's maps end below 32767 rows): each takes the colour of the pixel it
    projects to, as a direct lookup gives it (a smooth image, bilinear between pixel centres)."""
    import cv2

    from pipeline.stages.export import vertex_colours
    from pipeline.stages.lin import Raycaster

    yy, xx = np.mgrid[0:64, 0:64]
    img = np.stack([xx * 2, yy * 2, np.full_like(xx, 50)], -1).astype(np.uint8)  # BGR ramps
    (tmp_path / "frames").mkdir()
    cv2.imwrite(str(tmp_path / "frames" / "a.png"), img)
    g = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 200), np.linspace(-0.5, 0.5, 200)), -1).reshape(-1, 2)
    verts = np.c_[g, np.full(len(g), 2.0)]  # a plane facing the camera, 40000 vertices
    i = np.arange(199)[:, None] * 200 + np.arange(199)[None]
    faces = np.concatenate([np.stack([i, i + 1, i + 201], -1).reshape(-1, 3), np.stack([i, i + 201, i + 200], -1).reshape(-1, 3)])
    cams = dc.Camera(torch.tensor([[50.0, 50.0, 32.0, 32.0]]), torch.eye(3)[None], torch.zeros(1, 3), (64, 64))
    rgb = vertex_colours(verts, Raycaster(verts, faces), cams, ["a"], tmp_path, views=1)
    u, v = 50.0 * verts[:, 0] / 2.0 + 32.0, 50.0 * verts[:, 1] / 2.0 + 32.0  # pixel positions, centres at +0.5
    inner = (u > 1) & (u < 63) & (v > 1) & (v < 63)
    assert len(verts) > 32767 and inner.sum() > 30000
    # RGB out: red is the BGR image's third channel (50), green its rows' ramp, blue its columns'.
    np.testing.assert_allclose(rgb[inner, 2], 2 * (u[inner] - 0.5), atol=0.6)
    np.testing.assert_allclose(rgb[inner, 1], 2 * (v[inner] - 0.5), atol=0.6)
    assert (rgb[inner, 0] == 50).all()
