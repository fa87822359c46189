"""Known-pose reconstruction (DIST's sparse-depth setting): one view of depth, with or without
its mask, the placement given; no colour at all."""
import json
import shutil
import subprocess

import pytest

from test_recon import BIN, FAST, _cli, _expect_error
from test_renderer import _fitted_small_decoder

GIVEN = ["align.source=given", "align.init_file=gt/sim3.json"]


@pytest.fixture(scope="module")
def single(tmp_path_factory):
    """A one-view sparse-depth scene (100 depth points and a mask) and a tiny sphere prior."""
    root = tmp_path_factory.mktemp("single")
    out = root / "scene"
    r = subprocess.run([str(BIN / "dist-sim"), "scene=sparse_depth", f"out={out}", "shape.analytic=armchair",
                        "scene.intrinsics.width=80", "scene.intrinsics.height=60", "scene.intrinsics.fx=75.0"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert not (out / "images").exists() and len(list((out / "depth").iterdir())) == 1
    dec, code = _fitted_small_decoder()
    dec.save(root / "prior", codes=code[None])
    return out, root / "prior"


@pytest.mark.parametrize("with_mask", [True, False])
def test_one_view_with_depth_and_the_placement_given(single, tmp_path, with_mask):
    src, prior = single
    if not with_mask:
        src = shutil.copytree(src, tmp_path / "nomask")
        shutil.rmtree(src / "masks")
    work = tmp_path / "w"
    r = _cli(src, f"prior_dir={prior}", f"workdir={work}", *FAST, *GIVEN)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((work / "report.json").read_text())
    assert rep["frames_used"] == 1 and rep["poses_source"] == "given" and rep["chamfer_x1000"] > 0
    assert rep["stages"]["observe"]["masks"] is with_mask and rep["stages"]["optimize"]["used_depth"]
    init = json.loads((work / "init.json").read_text())
    gt = json.loads((src / "gt" / "sim3.json").read_text())
    assert init["source"] == "given" and init["sim3"]["scale"] == gt["scale"] and init["sim3"]["t"] == gt["t"]
    assert (work / "mesh.ply").exists() and not list((work / "frames").glob("*.png"))  # no colour to write
    assert (work / "overlays").is_dir() and list((work / "overlays").glob("*.png"))  # drawn on black


def test_what_one_view_cannot_do_is_one_line(single, tmp_path):
    src, prior = single
    P = f"prior_dir={prior}"
    _expect_error([src, P, f"workdir={tmp_path / 'w0'}", *FAST], "the visual hull needs at least 2 views with masks")
    _expect_error([src, P, f"workdir={tmp_path / 'w1'}", *FAST, "align.source=given"], "init.json: missing")
    _expect_error([src, P, f"workdir={tmp_path / 'w2'}", *FAST, *GIVEN, "optim.w_photo=0.1"], "needs colour frames")
    unposed = shutil.copytree(src, tmp_path / "unposed")
    (unposed / "cameras.json").unlink()
    _expect_error([unposed, P, f"workdir={tmp_path / 'w3'}", *FAST, *GIVEN], "no colour frames for COLMAP")
