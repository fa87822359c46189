"""Every input a user can get wrong: exit code 2 with one line naming the file and the problem
(no traceback, earlier outputs kept), or a correct result; interrupts and kills resume."""
import json
import random
import shutil
import signal
import subprocess
import time

import cv2
import numpy as np
import pytest
import torch

from test_recon import BIN, FAST, _cli, _copy, _expect_error, scene  # noqa: F401  (scene: the fixture)


@pytest.fixture(scope="module")
def finished(scene, tmp_path_factory):  # noqa: F811
    """A work dir in which every stage of the small scene has run."""
    src, prior = scene
    work = tmp_path_factory.mktemp("finished") / "work"
    r = _cli(src, f"prior_dir={prior}", f"workdir={work}", *FAST)
    assert r.returncode == 0, r.stderr[-2000:]
    return work


def _work(finished, tmp_path):
    return _copy(finished, tmp_path / "work")


def _edit_cameras(d, edit):
    doc = json.loads((d / "cameras.json").read_text())
    edit(doc)
    (d / "cameras.json").write_text(json.dumps(doc))


@pytest.mark.parametrize("edit, needle", [
    (lambda d: d.update(K="abc"), "K must be a finite 4 array"),
    (lambda d: d["frames"][1].update(R=[[1, 0], [0, 1, 0], [0, 0, 1]]), "R of frame 000001 must be a finite 3x3"),
    (lambda d: d["frames"][2].update(R=np.diag([1.0, 1.0, -1.0]).tolist()), "R of frame 000002 is not a rotation"),
    (lambda d: d["frames"][0].update(R=np.zeros((3, 3)).tolist()), "R of frame 000000 is not a rotation"),
    (lambda d: d["frames"][3].update(K=[-140, 140, 80, 60]), "fx, fy must be positive"),
    (lambda d: d.update(width=100, height=50), "is for 100x50 images, the frames are 160x120"),
])
def test_bad_cameras_json(scene, tmp_path, edit, needle):  # noqa: F811
    src, prior = scene
    d = _copy(src, tmp_path / "in")
    _edit_cameras(d, edit)
    work = tmp_path / "w"
    _expect_error([d, f"prior_dir={prior}", f"workdir={work}"], needle)
    assert (work / "ingest.done.json").exists()  # the stage before is kept


def test_bad_frames_and_observations(scene, tmp_path):  # noqa: F811
    src, prior = scene
    P = f"prior_dir={prior}"
    thin = tmp_path / "thin"
    (thin / "images").mkdir(parents=True)
    for i in range(3):
        cv2.imwrite(str(thin / "images" / f"{i:06d}.png"), np.full((1, 1000, 3), 100, np.uint8))
    _expect_error([thin, P, f"workdir={tmp_path / 'w0'}"], "both sides must be at least 16 pixels")

    twice = _copy(src, tmp_path / "twice")
    cv2.imwrite(str(twice / "images" / "000000.jpg"), cv2.imread(str(twice / "images" / "000000.png")))
    _expect_error([twice, P, f"workdir={tmp_path / 'w1'}"], "two frames named '000000'")

    full = _copy(src, tmp_path / "full")
    for f in (full / "masks").glob("*.png"):
        cv2.imwrite(str(f), np.full((120, 160), 255, np.uint8))
    _expect_error([full, P, f"workdir={tmp_path / 'w2'}"], "mask is all object")

    inf = _copy(src, tmp_path / "inf")
    (inf / "depth").mkdir()
    for i in range(8):
        d = np.full((120, 160), 2.0, np.float32)
        d[5, 5] = np.inf
        np.save(inf / "depth" / f"{i:06d}.npy", d)
    _expect_error([inf, P, f"workdir={tmp_path / 'w3'}"], "depth has infinite values")
    assert (tmp_path / "w3" / "poses.done.json").exists()

    ns = _copy(src, tmp_path / "ns")
    (ns / "cameras.json").unlink()
    frames = [{"file_path": f"images/{i:06d}.png", "transform_matrix": np.eye(4).tolist()} for i in range(8)]
    (ns / "transforms.json").write_text(json.dumps({"frames": frames}))  # no intrinsics
    _expect_error([ns, P, f"workdir={tmp_path / 'w4'}"], "intrinsics (fl_x, fl_y, cx, cy) of images/000000.png")
    del frames[3]["transform_matrix"]
    (ns / "transforms.json").write_text(json.dumps({"fl_x": 140, "fl_y": 140, "cx": 80, "cy": 60, "frames": frames}))
    _expect_error([ns, P, f"workdir={tmp_path / 'w5'}"], "each frame needs 'file_path' and 'transform_matrix'")


def test_bad_work_dir_prior_and_truth(scene, finished, tmp_path):  # noqa: F811
    src, prior = scene
    P = f"prior_dir={prior}"
    (tmp_path / "afile").write_text("x")
    _expect_error([src, P, f"workdir={tmp_path / 'afile'}"], "is a file, not a folder")
    _expect_error([src, P, f"workdir={tmp_path / 'fresh'}", "only=export"], "stage optimize has not finished")

    broken = tmp_path / "broken"
    shutil.copytree(prior, broken)
    pth = broken / "ModelParameters" / "latest.pth"
    pth.write_bytes(pth.read_bytes()[:200])
    work = _work(finished, tmp_path)
    _expect_error([src, f"prior_dir={broken}", f"workdir={work}", *FAST, "force=[align]"], "not a readable prior")
    pth.unlink()
    _expect_error([src, f"prior_dir={broken}", f"workdir={work}", *FAST, "force=[align]"], "not a readable prior")
    assert (work / "observe.done.json").exists()

    other = _copy(src, tmp_path / "other")
    doc = json.loads((other / "gt" / "cameras.json").read_text())
    for k, f in enumerate(doc["frames"]):
        f["name"] = f"x{k}"
    (other / "gt" / "cameras.json").write_text(json.dumps(doc))
    _expect_error([other, P, f"workdir={work}", *FAST, "only=evaluate"], "at least 3 are needed")


def test_any_legal_path_works(scene, tmp_path):  # noqa: F811
    src, prior = scene
    odd = _copy(src, tmp_path / "vidéo, a=b 'x' [1] ${y}")
    r = _cli(odd, f"prior_dir={prior}", "only=ingest", f"workdir={tmp_path / 'w'}")
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "w" / "frames.json").read_text())["frames"]


def test_damaged_or_missing_intermediate_files_are_remade(scene, finished, tmp_path):  # noqa: F811
    src, prior = scene
    args = [src, f"prior_dir={prior}", *FAST]
    work = _work(finished, tmp_path)
    result = json.loads((work / "optim" / "result.json").read_text())
    (work / "ingest.done.json").write_text('{"key": "ab')  # cut short
    (work / "optim" / "result.json").unlink()
    next((work / "frames").glob("*.png")).unlink()
    r = _cli(*args, f"workdir={work}")
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((work / "report.json").read_text())
    assert not rep["stages"]["ingest"]["skipped"] and rep["stages"]["poses"]["skipped"]
    assert json.loads((work / "optim" / "result.json").read_text())["code"] == result["code"]

    (work / "observe" / "masks.npy").unlink()
    r = _cli(*args, f"workdir={work}", "force=[optimize]")
    assert r.returncode == 0, r.stderr[-2000:]
    assert np.load(work / "observe" / "masks.npy").any()
    assert json.loads((work / "optim" / "result.json").read_text())["code"] == result["code"]

    (work / "observe" / "masks.npy").unlink()  # a stage run alone does not remake what it reads
    _expect_error([*args, f"workdir={work}", "only=optimize", "force=[optimize]"], "masks.npy: missing")

    r = _cli(*args, f"workdir={work}", "ingest.max_side=80")  # other frames: every stage after them again
    assert r.returncode == 0, r.stderr[-2000:]
    assert np.load(work / "observe" / "masks.npy").shape[1:] == (60, 80)
    assert not json.loads((work / "report.json").read_text())["stages"]["observe"]["skipped"]


def test_frames_without_pose_are_a_warning_in_the_summary(scene, tmp_path):  # noqa: F811
    src, prior = scene
    d = _copy(src, tmp_path / "in")
    _edit_cameras(d, lambda doc: doc.update(frames=doc["frames"][:6]))
    r = _cli(d, f"prior_dir={prior}", f"workdir={tmp_path / 'w'}", *FAST)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "warning: poses: 2 of 8 frames have no pose and are left out: 000006, 000007" in r.stderr


def _run_until(args, ckpt, at_least: int, sig) -> tuple[int, str]:
    """Start dist-recon, send ``sig`` once its checkpoint has reached ``at_least`` steps."""
    # SIGINT handled as after Ctrl-C in a terminal: a suite started in the background (nohup,
    # `&`) ignores SIGINT, its children inherit that, and Python then installs no
    # KeyboardInterrupt handler; the signal was lost and the run went on (two failed CI runs in
    # session 21).
    proc = subprocess.Popen([str(BIN / "dist-recon"), *map(str, args), "threads=1"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    t0 = time.time()
    while time.time() - t0 < 240 and proc.poll() is None:
        try:
            if ckpt.exists() and torch.load(ckpt, weights_only=False)["it"] >= at_least:
                break
        except Exception:  # caught mid-replace
            pass
        time.sleep(0.1)
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        proc.kill()  # not left running its 4,000 steps beside the rest of the suite
        raise
    return proc.returncode, err


def test_ctrl_c_is_one_line_and_exit_130(scene, tmp_path):  # noqa: F811
    src, prior = scene
    work = tmp_path / "w"
    rc, err = _run_until([src, f"prior_dir={prior}", f"workdir={work}", *FAST, "optim.iters=4000",
                          "optim.ckpt_every=2"], work / "optim" / "ckpt.pt", 2, signal.SIGINT)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 130 and "Traceback" not in err and len(lines) == 1 and "interrupted" in lines[0], err
    assert (work / "align.done.json").exists() and not (work / "optimize.done.json").exists()


def test_killed_three_times_resumes_to_the_same_result(scene, tmp_path):  # noqa: F811
    """SIGKILL at three random steps of optimize, the last checkpoint damaged once: the
    result is the uninterrupted one's."""
    src, prior = scene
    args = [src, f"prior_dir={prior}", *FAST, "optim.iters=24", "optim.ckpt_every=2", "optim.keep_best=false"]
    ref = tmp_path / "ref"
    assert _cli(*args, f"workdir={ref}").returncode == 0
    work = tmp_path / "killed"
    ckpt = work / "optim" / "ckpt.pt"
    rng = random.Random(7)
    for at in sorted(rng.sample(range(4, 22, 2), 3)):
        _run_until([*args, f"workdir={work}"], ckpt, at, signal.SIGKILL)
        assert not (work / "optimize.done.json").exists()
    ckpt.write_bytes(ckpt.read_bytes()[:100])  # the last checkpoint damaged: the one before serves
    r = _cli(*args, f"workdir={work}")
    assert r.returncode == 0, r.stderr[-2000:]
    warned = json.loads((work / "optimize.done.json").read_text())["warnings"]
    assert "is damaged" in warned[0] and "resumed from" in warned[1] and "(step 0)" not in warned[1], warned
    a = json.loads((ref / "optim" / "result.json").read_text())
    b = json.loads((work / "optim" / "result.json").read_text())
    np.testing.assert_allclose(a["code"], b["code"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(a["sim3"]["t"], b["sim3"]["t"], rtol=0, atol=1e-6)


def test_two_inputs_of_the_same_name_get_their_own_default_work_dirs(scene, tmp_path):  # noqa: F811
    src, prior = scene
    a = _copy(src, tmp_path / "a" / "scene")
    b = _copy(src, tmp_path / "b" / "scene")

    def run(video):
        r = subprocess.run([str(BIN / "dist-recon"), str(video), "only=ingest", "threads=1"], cwd=tmp_path,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        return {p.name for p in (tmp_path / "outputs").iterdir()}

    assert run(a) == {"scene"}
    second = run(b) - {"scene"}
    assert len(second) == 1 and next(iter(second)).startswith("scene-")
    assert run(a) == run(b) == {"scene", *second}  # each keeps its own
    for d in (tmp_path / "outputs").iterdir():
        assert json.loads((d / "run.json").read_text())["input"] in (str(a), str(b))
