"""DIST's evaluation tables: the DeepSDF baseline's samples, frozen parameters, camera errors,
the observation modes, and ``dist-tables`` end to end on a tiny prior (runs, resumes)."""
import csv
import json
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

import dist_core as dc
from pipeline.config import compose
from pipeline.experiments import tables
from pipeline.formats import Similarity, read_cameras, write_cameras
from pipeline.stages.deepsdf import depth_samples
from pipeline.stages.evaluate import camera_errors

from test_known_pose import GIVEN, single  # noqa: F401  (the one-view fixture)
from test_recon import BIN, FAST, _cli, _expect_error, scene  # noqa: F401  (the handheld fixture)


def _sphere_depth(cams: dc.Camera, centre: np.ndarray, r: float) -> np.ndarray:
    """Closed-form z-depth [B, H, W] of a sphere (0 where a ray misses it)."""
    o, d, dz = cams.rays()
    oc = o.double().numpy() - centre
    d, dz = d.double().numpy(), dz.double().numpy()
    b = (oc * d).sum(-1)
    disc = b ** 2 - ((oc ** 2).sum(-1) - r ** 2)
    t = -b - np.sqrt(np.maximum(disc, 0))
    return np.where(disc > 0, t * dz, 0).reshape(cams.B, *cams.size)


def test_deepsdf_samples_lie_on_and_beside_the_surface_in_the_canonical_frame():
    # A sphere of radius 0.5 (canonical) placed by a similarity: the samples, mapped back,
    # sit on it (SDF 0), eta in front of it along the ray (outside) and eta behind (inside).
    R = dc.so3_exp(torch.tensor([[0.3, -0.2, 0.5]], dtype=torch.float64))[0].numpy()
    sim = Similarity(0.8, R, np.array([0.1, -0.2, 0.3]))
    cams = dc.Camera.unit_sphere_views(24, [20.0, 150.0]).to(dtype=torch.float64)
    cams = dc.Camera(cams.K, cams.R, cams.t - cams.R @ torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64), cams.size)
    depth = _sphere_depth(cams, sim.t, 0.5 * sim.scale)
    pos, neg, n = depth_samples(cams, depth, sim, eta=0.025)
    assert n == int((depth > 0).sum()) > 50 and len(pos) == n and len(neg) == 2 * n
    on, behind = neg[:n], neg[n:]
    assert np.abs(np.linalg.norm(on[:, :3], axis=1) - 0.5).max() < 1e-5 and (on[:, 3] == 0).all()
    assert (np.linalg.norm(pos[:, :3], axis=1) > 0.5).all() and np.allclose(pos[:, 3], 0.025)
    assert (np.linalg.norm(behind[:, :3], axis=1) < 0.5).all() and np.allclose(behind[:, 3], -0.025)
    # the front and back samples are eta along the same line through the surface point
    assert np.allclose(np.linalg.norm(pos[:, :3] - on[:, :3], axis=1), 0.025, atol=1e-6)


def test_observation_modes_set_what_the_fit_uses():
    base = ["input=/x", "workdir=/y"]
    got = {o: compose("recon", base + [f"observation={o}"]) for o in [*tables.OBSERVATIONS, "silhouette_photometric"]}
    assert got["depth"].observe.masks == "none" and got["depth"].optim.w_depth == 1
    assert got["silhouette"].observe.masks == "auto" and got["silhouette"].optim.w_depth == 0  # masks/, else estimated
    assert got["silhouette_depth"].optim.w_depth == 1 and got["silhouette_depth"].observe.masks == "auto"
    assert got["photometric"].optim.w_photo > 0 and got["photometric"].optim.w_depth == 0
    both = got["silhouette_photometric"].optim
    assert both.w_sil == 1 and 0 < both.w_photo < 1 and both.w_depth == 0 and both.lr_code == 0.01
    assert compose("recon", base).observe.masks == "auto"  # no mode: everything the input has


def test_the_warp_by_default_only_beside_masks_of_colour_frames_without_depth():
    from pipeline.stages.optimize import AUTO_PHOTO, photo_weight

    auto = compose("recon", ["input=/x", "workdir=/y"])
    assert auto.optim.w_photo is None
    assert photo_weight(auto, colour=True, masks="given", depth=False, views=40) == AUTO_PHOTO["given"] > 0
    # Estimated masks lean on the colours more than given ones.
    assert photo_weight(auto, colour=True, masks="estimated", depth=False, views=40) > AUTO_PHOTO["given"]
    # Unless they agree with their hull as well as a car's do: then they count as given.
    from pipeline.stages.optimize import AGREEING_HULL
    for a, w in ((None, AUTO_PHOTO["estimated"]), (AGREEING_HULL - 0.01, AUTO_PHOTO["estimated"]),
                 (AGREEING_HULL, AUTO_PHOTO["given"])):
        assert photo_weight(auto, colour=True, masks="estimated", depth=False, views=40, agreement=a) == w
    assert photo_weight(auto, colour=True, masks="given", depth=False, views=40, agreement=0.0) == AUTO_PHOTO["given"]
    for off in ({"colour": False}, {"masks": None}, {"depth": True}, {"views": 1}):
        for source in ("given", "estimated"):
            assert photo_weight(auto, **{"colour": True, "masks": source, "depth": False, "views": 40, **off}) == 0
    for o, w in (("silhouette", 0.0), ("silhouette_depth", 0.0), ("photometric", 1.0)):  # a mode says what it uses
        cfg = compose("recon", ["input=/x", "workdir=/y", f"observation={o}"])
        assert photo_weight(cfg, colour=True, masks="estimated", depth=False, views=40) == w
    given = compose("recon", ["input=/x", "workdir=/y", "optim.w_photo=0.2"])
    assert photo_weight(given, colour=True, masks=None, depth=True, views=2) == 0.2


def test_deepsdf_method_and_depth_only_on_one_view(single, tmp_path):  # noqa: F811
    src, prior = single
    r = _cli(src, f"prior_dir={prior}", f"workdir={tmp_path / 'd'}", *FAST, *GIVEN, "method=deepsdf", "deepsdf.iters=30")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((tmp_path / "d" / "optim" / "result.json").read_text())
    rep = json.loads((tmp_path / "d" / "report.json").read_text())
    assert res["method"] == "deepsdf" and res["depth_points"] == 100 and rep["chamfer_x1000"] > 0
    r = _cli(src, f"prior_dir={prior}", f"workdir={tmp_path / 'm'}", *FAST, *GIVEN, "observation=depth")
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((tmp_path / "m" / "report.json").read_text())
    assert rep["stages"]["observe"]["masks"] is False and rep["stages"]["optimize"]["used_depth"]
    _expect_error([src, f"prior_dir={prior}", f"workdir={tmp_path / 'e'}", *FAST, *GIVEN, "method=deep"],
                  "method: must be dist or deepsdf or lin")


def _rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_camera_errors_against_a_known_perturbation(single, tmp_path):  # noqa: F811
    # A camera turned 5 degrees about its own optical axis keeps its centre: the rotation
    # error is 5 degrees and the translation error 0; moved along its axis by 10% of its
    # distance, the other way round.
    src, prior = single
    scene = shutil.copytree(src, tmp_path / "s")
    cf = read_cameras(scene / "gt" / "cameras.json")
    work = tmp_path / "w"
    work.mkdir()
    cam = cf.camera()
    Rz = torch.tensor(_rot_z(5.0))
    turned = dc.Camera(cam.K, Rz @ cam.R, (Rz @ cam.t[..., None])[..., 0], cam.size)
    write_cameras(work / "cameras.json", turned, cf.names, source="given")
    dist_obj = np.linalg.norm(cam.centers.numpy()[0] - json.loads((scene / "gt" / "sim3.json").read_text())["t"])
    moved = dc.Camera(cam.K, cam.R, cam.t + torch.tensor([0.0, 0.0, 0.1 * dist_obj]), cam.size)
    (work / "optim").mkdir()
    write_cameras(work / "optim" / "cameras.json", moved, cf.names, source="given+refined")
    e = camera_errors(work, scene / "gt")
    assert e["rot_err_before"][0] == pytest.approx(5.0, abs=1e-6) and e["trans_err_before"][0] == pytest.approx(0, abs=1e-9)
    assert e["rot_err_after"][0] == pytest.approx(0, abs=1e-5) and e["trans_err_after"][0] == pytest.approx(0.1, rel=1e-6)


def test_frozen_shape_and_placement_leave_only_the_cameras(single, tmp_path):  # noqa: F811
    src, prior = single
    scene = shutil.copytree(src, tmp_path / "s")
    code = [0.01 * i for i in range(8)]
    sim3 = json.loads((scene / "gt" / "sim3.json").read_text())
    (scene / "fixed.json").write_text(json.dumps({"sim3": sim3, "code": code}))
    args = [scene, f"prior_dir={prior}", *FAST, "align.source=given", "align.init_file=fixed.json",
            "optim.freeze_code=true", "optim.freeze_sim=true"]
    r = _cli(*args, f"workdir={tmp_path / 'w'}", "optim.refine_cameras=true", "optim.w_cam=0", "optim.lr_cam=0.01",
             "optim.keep_best=false")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((tmp_path / "w" / "optim" / "result.json").read_text())
    assert res["code"] == pytest.approx(code, abs=1e-7) and res["sim3"]["t"] == pytest.approx(sim3["t"], abs=1e-12)
    assert res["camera_updates"]["max_rotation_deg"] > 0  # the camera did move
    rep = json.loads((tmp_path / "w" / "report.json").read_text())
    assert len(rep["cameras"]["rot_err_after"]) == 1
    _expect_error([*args, f"workdir={tmp_path / 'x'}"], "nothing is left to optimise")
    _expect_error([src, f"prior_dir={prior}", f"workdir={tmp_path / 'y'}", *FAST, *GIVEN, "optim.freeze_code=true"],
                  "optim.freeze_code keeps a given code")


def test_tables_markdown_medians_and_ratios():
    rows = [{"category": "sofa", "shape": f"s{i}", "method": m, "level": lv, "chamfer_x1000": v * (1 + i), "seconds": 1.0}
            for i in range(3) for m, lv, v in (("deepsdf", "20", 4.0), ("dist_mask", "20", 1.0), ("dist_mask", "dense", 0.8),
                                               ("dist", "20", 2.0), ("ceiling", "dense", 0.5))]
    md = tables.sparse_markdown(rows, ["dense", "20"], "cmd")
    assert "| sofa | 3 | dist_mask | 1.600 (1 s) | 2.000 (1 s) |" in md  # medians over the three shapes
    assert "| sofa | 0.25 | 1.25 |" in md  # 2.0 / 8.0 and 2.0 / 1.6


def test_dist_tables_video_runs_two_methods_from_one_start(scene, tmp_path):  # noqa: F811
    # One chair as a small pmo scene, the Lin-style baseline and DIST with masks, true cameras:
    # the table's columns, the same alignment start in both runs, the figure, and a rerun that
    # runs nothing.
    _, prior = scene
    cmd = [str(BIN / "dist-tables"), "video", "--categories", "chair", "--n", "1", "--methods", "lin", "dist_mask",
           "--colmap-methods", "--jobs", "1", "--work", str(tmp_path / "work"), "--out", str(tmp_path / "out"),
           "--sim", "scene.intrinsics.width=64", "scene.intrinsics.height=64", "scene.intrinsics.fx=70.0",
           "scene.trajectory.azimuth_step_deg=60", "--", f"prior_dir={prior}", *FAST, "lin.resolution=24"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-1500:] + r.stderr[-1500:]
    with open(tmp_path / "out" / "video.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == tables.VIDEO_COLUMNS
    assert {(r["method"], r["cameras"]) for r in rows} == {("lin", "true"), ("dist_mask", "true"), ("ceiling", "true")}
    for r in rows:
        if r["method"] != "ceiling":
            assert float(r["chamfer_x1000"]) == pytest.approx(float(r["chamfer_acc"]) + float(r["chamfer_comp"]))
    runs = tmp_path / "work" / "video" / "runs" / "chair" / "chair-10000"
    starts = [json.loads((runs / f"{m}-true" / "init.json").read_text())["sim3"] for m in ("lin", "dist_mask")]
    assert starts[0] == starts[1]  # the same alignment start
    assert (tmp_path / "out" / "video.png").exists() and "dist_mask / lin" in (tmp_path / "out" / "video.md").read_text()
    logs = sorted((tmp_path / "work" / "video" / "logs").glob("*.log"))
    before = [p.read_text() for p in logs]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and [p.read_text() for p in logs] == before  # nothing ran again
    # A record whose dist_mask settings differ from today's (as a changed default would make
    # them): only dist_mask's cell runs again; lin's recorded row is kept as it was.
    record = tmp_path / "out" / "video.json"
    doc = json.loads(record.read_text())
    lin_row = next(r for r in doc["rows"] if r["method"] == "lin")
    doc["settings_key"], doc["method_keys"]["dist_mask"] = "older", "older"
    record.write_text(json.dumps(doc))
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-1500:] + r.stderr[-1500:]
    new = "".join(p.read_text() for p in logs)[len("".join(before)):]
    ran = [line for line in new.splitlines() if line.startswith("$ ")]
    assert len(ran) == 1 and "dist_mask-true" in ran[0] and "dist-sim" not in new
    doc = json.loads(record.read_text())
    assert next(r for r in doc["rows"] if r["method"] == "lin") == lin_row
    assert {r["method"] for r in doc["rows"]} == {"lin", "dist_mask", "ceiling"} and doc["method_keys"]["dist_mask"] != "older"


def test_video_record_keeps_the_rows_of_methods_whose_settings_held(tmp_path):
    """One key a method: a changed setting of one method leaves the others' keys (and their
    recorded rows) alone; a record without method keys counts only under the same table key."""
    base = tables.resolved_runs(tables.VIDEO_BASE, tables.VIDEO_METHODS, [], ["chair"])
    keys = tables.method_keys(tables.VIDEO_BASE, tables.VIDEO_METHODS, [], [], base)
    changed = dict(tables.VIDEO_METHODS, dist_photo=[*tables.VIDEO_METHODS["dist_photo"], "optim.lr_code=0.003"])
    keys2 = tables.method_keys(tables.VIDEO_BASE, changed, [], [], tables.resolved_runs(tables.VIDEO_BASE, changed, [], ["chair"]))
    assert {m for m in keys if keys[m] != keys2[m]} == {"dist_photo"}
    keys3 = tables.method_keys(tables.VIDEO_BASE, tables.VIDEO_METHODS, ["optim.iters=10"], [], base)
    assert all(keys3[m] != keys[m] for m in tables.VIDEO_METHODS) and keys3["ceiling"] == keys["ceiling"]
    rows = [{"category": "chair", "shape": "chair-10000", "method": m, "cameras": "true"} for m in keys]
    (tmp_path / "video.json").write_text(json.dumps({"settings_key": "old", "method_keys": keys, "rows": rows}))
    kept = tables.recorded(tmp_path, "video", "new", keys2)[("chair", "chair-10000")]
    assert {r["method"] for r in kept} == set(keys) - {"dist_photo"}
    assert len(tables.recorded(tmp_path, "video", "old", keys2)[("chair", "chair-10000")]) == len(keys)  # same table key
    (tmp_path / "video.json").write_text(json.dumps({"settings_key": "old", "rows": rows}))  # made before method keys
    assert tables.recorded(tmp_path, "video", "new", keys2) == {}


def test_dist_tables_sparse_depth_runs_and_resumes(single, tmp_path):  # noqa: F811
    # One sofa, one level, a tiny prior and short fits: the whole harness (dist-sim, two
    # dist-recon multiruns, the table files); the rerun finds every cell and runs nothing.
    _, prior = single
    cmd = [str(BIN / "dist-tables"), "sparse_depth", "--categories", "sofa", "--n", "1", "--levels", "20", "--jobs", "1",
           "--work", str(tmp_path / "work"), "--out", str(tmp_path / "out"), "--",
           f"prior_dir={prior}", "optim.iters=4", "deepsdf.iters=20", "export.resolution=32", "evaluate.n_points=2000"]
    cmd[cmd.index("--"):cmd.index("--")] = ["--sim", "scene.intrinsics.width=80", "scene.intrinsics.height=60",
                                            "scene.intrinsics.fx=75.0"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-1500:] + r.stderr[-1500:]
    with open(tmp_path / "out" / "sparse_depth.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == tables.SPARSE_COLUMNS
    got = {(r["method"], r["level"]) for r in rows}
    assert got == {("dist", "20"), ("dist_mask", "20"), ("deepsdf", "20"), ("ceiling", "dense"), ("mean_shape", "dense")}
    assert all(float(r["chamfer_x1000"]) > 0 for r in rows if r["method"] in ("dist", "dist_mask", "deepsdf"))
    doc = json.loads((tmp_path / "out" / "sparse_depth.json").read_text())
    assert doc["command"].startswith("dist-tables sparse_depth") and (tmp_path / "out" / "sparse_depth.png").exists()
    logs = sorted((tmp_path / "work" / "sparse_depth" / "logs").glob("*.log"))
    before = [p.read_text() for p in logs]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and [p.read_text() for p in logs] == before  # nothing ran again
    # and a sweep's jobs collected into one table
    sweep_dir = tmp_path / "work" / "sparse_depth" / "runs" / "sofa" / "sofa-10000" / "dist"
    r = subprocess.run([str(BIN / "dist-tables"), "collect", str(sweep_dir)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    with open(sweep_dir / "summary.csv") as f:
        jobs = {row["job"]: row for row in csv.DictReader(f)}
    assert set(jobs) == {"observation=depth", "observation=silhouette_depth"}  # named by what the sweep varies
    assert all(float(j["seconds"]) > 0 and float(j["chamfer_x1000"]) > 0 for j in jobs.values())


def test_video_key_sees_what_the_runs_resolve_to():
    """The video table's record key holds each method's composed settings and the priors'
    weights: a default or config-group change the table passes no override for (the
    photometric mode's code rate) makes the recorded rows stale."""
    m = {"dist_photo": tables.VIDEO_METHODS["dist_photo"]}
    r = tables.resolved_runs(tables.VIDEO_BASE, m, [], ["chair"])
    assert r["runs"]["dist_photo"]["optim"]["lr_code"] == 0.001  # configs/observation/photometric.yaml
    assert r["runs"]["dist_photo"]["optim"]["w_sil"] == 0.0 and len(r["priors"]["chair"]) == 12
    other = tables.resolved_runs(tables.VIDEO_BASE, m, ["optim.lr_code=0.01", "hydra/launcher=joblib"], ["chair"])
    assert other["runs"]["dist_photo"]["optim"]["lr_code"] == 0.01
    assert tables.settings_key(r) != tables.settings_key(other)


def test_an_option_at_its_neutral_value_leaves_the_keys_as_they_were():
    """A setting added after a record was made (``optim.start_trials``) is left out of a
    method's key while it changes nothing (0 or 1 trials), and counts once it does."""
    m = {"dist_mask": tables.VIDEO_METHODS["dist_mask"]}
    plain = tables.resolved_runs(tables.VIDEO_BASE, m, [], ["chair"])
    assert "start_trials" not in plain["runs"]["dist_mask"]["optim"]
    assert "start_candidates" in plain["runs"]["dist_mask"]["optim"]  # only the listed fields go
    one = tables.resolved_runs(tables.VIDEO_BASE, m, ["optim.start_trials=1", "optim.start_trial_steps=7"], ["chair"])
    assert tables.settings_key(one) == tables.settings_key(plain)
    three = tables.resolved_runs(tables.VIDEO_BASE, m, ["optim.start_trials=3"], ["chair"])
    assert three["runs"]["dist_mask"]["optim"]["start_trials"] == 3
    assert tables.settings_key(three) != tables.settings_key(plain)
    assert "hull_dilate" not in plain["runs"]["dist_mask"]["align"]  # align.hull_dilate: off is neutral too
    dilated = tables.resolved_runs(tables.VIDEO_BASE, m, ["align.hull_dilate=true"], ["chair"])
    assert tables.settings_key(dilated) != tables.settings_key(plain)
    # the committed record's keys hold (made before the option existed)
    rec = json.loads((Path(__file__).resolve().parents[1] / "docs" / "tables" / "video.json").read_text())
    keys = tables.method_keys(tables.VIDEO_BASE, tables.VIDEO_METHODS, [], [],
                              tables.resolved_runs(tables.VIDEO_BASE, tables.VIDEO_METHODS, [], ["chair", "plane", "car"]))
    assert keys == rec["method_keys"]
