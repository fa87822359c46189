"""dist-recon end to end on a small simulated scene, bad input, and resuming a killed run."""
import csv
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from test_renderer import _fitted_small_decoder

BIN = Path(sys.executable).parent
FAST = ["optim.iters=6", "optim.image_side=48", "align.headings=2", "align.refine_rounds=1", "optim.rays_per_view=256", "align.views=3", "export.resolution=48",
        "export.overlays=1", "ingest.max_frames=8", "evaluate.n_points=3000"]


def _cli(*args, timeout=300, cwd=None):
    # One torch thread a run: the suite runs two workers on two cores, and spinning
    # intra-op threads slow down many times under contention.
    return subprocess.run([str(BIN / "dist-recon"), *map(str, args), "threads=1"], capture_output=True, text=True,
                          timeout=timeout, cwd=cwd)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A small handheld scene with its true cameras given (no COLMAP), and a tiny sphere prior."""
    root = tmp_path_factory.mktemp("recon")
    out = root / "scene"
    r = subprocess.run([str(BIN / "dist-sim"), "scene=handheld", f"out={out}", "shape.analytic=armchair", "scene.cameras=given",
                        "scene.trajectory.frames=8", "scene.intrinsics.width=160", "scene.intrinsics.height=120",
                        "scene.intrinsics.fx=140.0"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    dec, code = _fitted_small_decoder()
    dec.save(root / "prior", codes=code[None])
    return out, root / "prior"


def _copy(scene_dir, dst):
    shutil.copytree(scene_dir, dst)
    return dst


def test_end_to_end_report_and_rerun_skips(scene, tmp_path):
    src, prior = scene
    work = tmp_path / "work"
    r = _cli(src, f"prior_dir={prior}", f"workdir={work}", *FAST)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads((work / "report.json").read_text())
    for k in ("chamfer_x1000", "stages", "settings", "frames_used", "poses_source"):
        assert k in rep
    assert rep["poses_source"] == "given" and rep["frames_used"] == 8
    assert rep["chamfer_x1000"] is not None and np.isfinite(rep["chamfer_x1000"])
    assert all("seconds" in v for v in rep["stages"].values())
    for f in ("mesh.ply", "mesh_canonical.ply", "report.md", "optim/log.csv", "init.json", "report/curves.png",
              "report/mesh_views.png"):
        assert (work / f).exists(), f
    assert "report/mesh_views.png" in (work / "report.md").read_text()
    import trimesh

    rgb = trimesh.load(work / "mesh.ply", process=False).visual.vertex_colors[:, :3]
    assert rep["stages"]["export"]["coloured"] and (rgb != 128).any(1).mean() > 0.5  # most vertices seen
    assert "Chamfer x1000" in r.stderr and "mesh.ply" in r.stderr
    res = json.loads((work / "optim" / "result.json").read_text())
    log = list(csv.DictReader(open(work / "optim" / "log.csv")))
    val = [float(r["val_iou"]) for r in log if r.get("val_iou")]
    assert val and res["last_val_iou"] == val[-1]
    assert all(int(r["queries"]) > 0 for r in log)  # each step's render, machine-independent
    import cv2

    from pipeline.experiments.overview import main as overview

    overview([str(work), str(tmp_path / "overview.png"), "--height", "120"])
    shot = cv2.imread(str(next((work / "overlays").glob("*.png"))))
    pic = cv2.imread(str(tmp_path / "overview.png"))
    assert pic.shape == (120, round(shot.shape[1] * 120 / shot.shape[0]) + 120, 3)  # one overlay and the mesh
    if res["kept_iter"] == 6:  # the last state, unless a checkpoint (or the start) beat it by the margin
        assert res["kept_val_iou"] == val[-1] and max(val) <= val[-1] + 0.02 + 1e-9
    else:
        assert res["kept_val_iou"] >= max(val) and res["kept_val_iou"] > val[-1] + 0.02
    init = json.loads((work / "init.json").read_text())
    assert len(init["hypotheses"]) == 2 + 2  # two headings, one refinement round of two
    r2 = _cli(src, f"prior_dir={prior}", f"workdir={work}", *FAST)
    assert r2.returncode == 0
    rep2 = json.loads((work / "report.json").read_text())
    assert all(v["skipped"] for v in rep2["stages"].values())
    # A fit that ends elsewhere under the same settings (a removed checkpoint rerun) is meshed again.
    res["code"][0] += 0.05
    (work / "optim" / "result.json").write_text(json.dumps(res))
    assert _cli(src, f"prior_dir={prior}", f"workdir={work}", *FAST).returncode == 0
    ran = json.loads((work / "run.json").read_text())["stages"]
    assert ran["export"]["ran"] and not ran["optimize"]["ran"]


def test_a_fit_that_never_beats_its_start_says_so(scene, tmp_path):
    """keep_best falling back to step 0 means the mesh is the start shape: a warning, not silence."""
    src, prior = scene
    work = tmp_path / "work"
    r = _cli(src, f"prior_dir={prior}", f"workdir={work}", *FAST, "optim.val_every=3", "optim.lr_sim=0.5")
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((work / "optim" / "result.json").read_text())
    assert res["kept_iter"] == 0 and res["kept_val_iou"] > res["last_val_iou"] + 0.02
    assert "never beat its start" in r.stderr
    assert "never beat its start" in (work / "report.md").read_text()


def test_alignment_finds_the_object(scene, tmp_path):
    """The visual hull's centre and size match the truth (given cameras share gt's world)."""
    src, prior = scene
    work = tmp_path / "w"
    assert _cli(src, f"prior_dir={prior}", f"workdir={work}", "only=ingest").returncode == 0
    for st in ("poses", "observe", "align"):
        assert _cli(src, f"prior_dir={prior}", f"workdir={work}", f"only={st}", *FAST).returncode == 0
    init = json.loads((work / "init.json").read_text())["sim3"]
    gt = json.loads((src / "gt" / "sim3.json").read_text())
    assert np.linalg.norm(np.array(init["t"]) - np.array(gt["t"])) < 0.15 * gt["scale"]
    assert abs(init["scale"] / gt["scale"] - 1) < 0.25


def test_alignment_places_a_round_pedestal_table_on_a_sweep(scene, tmp_path):
    """A round table on a cross foot, turned 20 degrees and seen from the hand-held sweep
    (140 degrees, given cameras): the box finds no sharp heading, the pedestal fits the
    outlines best, its eight turns are the hypotheses, and the start is placed within a few
    percent (a box sat 0.22 of the size too high on such a table: tests/test_align.py)."""
    import trimesh
    from test_align import _pedestal_table

    _, prior = scene
    mesh, src, work = tmp_path / "pedestal.ply", tmp_path / "scene", tmp_path / "w"
    trimesh.Trimesh(*_pedestal_table("cross")).export(mesh)
    r = subprocess.run([str(BIN / "dist-sim"), "scene=handheld", f"out={src}", f"shape.mesh={mesh}", "shape.category=table",
                        "scene.cameras=given", "scene.trajectory.frames=8", "scene.intrinsics.width=160",
                        "scene.intrinsics.height=120", "scene.intrinsics.fx=140.0", "scene.placement.yaw_deg=20"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    for st in ("ingest", "poses", "observe", "align"):
        assert _cli(src, f"prior_dir={prior}", f"workdir={work}", f"only={st}", *FAST).returncode == 0
    init = json.loads((work / "init.json").read_text())
    gt = json.loads((src / "gt" / "sim3.json").read_text())
    assert init["placement"] == "pedestal", (init["box_axes"], init["solids_rms_px"])
    assert len(init["hypotheses"]) == 8
    assert np.linalg.norm(np.array(init["sim3"]["t"]) - np.array(gt["t"])) < 0.05 * gt["scale"], init["sim3"]
    assert abs(init["sim3"]["scale"] / gt["scale"] - 1) < 0.05, init["sim3"]


def _expect_error(args, needle):
    r = _cli(*args)
    assert r.returncode == 2, (r.returncode, r.stderr[-1500:])
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert needle in lines[0], lines[0]


def test_bad_input_gets_one_line_and_exit_code_2(scene, tmp_path):
    src, prior = scene
    P = f"prior_dir={prior}"
    _expect_error([tmp_path / "nope", P], "no such directory")
    empty = tmp_path / "empty"
    empty.mkdir()
    _expect_error([empty, P, f"workdir={tmp_path / 'w0'}"], "no video file")
    (empty / "images").mkdir()
    _expect_error([empty, P, f"workdir={tmp_path / 'w1'}"], "no .png or .jpg frames")
    # A given work dir holds Hydra's own files too: nothing lands in ./outputs/<input name>.
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    r = _cli(empty, P, f"workdir={tmp_path / 'w1b'}", cwd=cwd)
    assert r.returncode == 2 and "no .png or .jpg frames" in r.stderr, r.stderr
    assert (tmp_path / "w1b" / ".hydra").is_dir() and not (cwd / "outputs").exists()
    bad_video = tmp_path / "badvideo"
    bad_video.mkdir()
    (bad_video / "clip.mp4").write_bytes(b"not a video at all")
    _expect_error([bad_video, P, f"workdir={tmp_path / 'w2'}"], "clip.mp4")

    mixed = _copy(src, tmp_path / "mixed")
    img = cv2.imread(str(mixed / "images" / "000003.png"))
    cv2.imwrite(str(mixed / "images" / "000003.png"), cv2.resize(img, (80, 60)))
    _expect_error([mixed, P, f"workdir={tmp_path / 'w3'}"], "mixed sizes")

    fewer = _copy(src, tmp_path / "fewer")
    (fewer / "masks" / "000004.png").unlink()
    _expect_error([fewer, P, f"workdir={tmp_path / 'w4'}"], "none for frame '000004'")

    small_mask = _copy(src, tmp_path / "smallmask")
    cv2.imwrite(str(small_mask / "masks" / "000002.png"), np.zeros((10, 10), np.uint8))
    _expect_error([small_mask, P, f"workdir={tmp_path / 'w5'}"], "mask is 10x10")

    for name, arr, needle in [("dtype", np.zeros((120, 160), np.uint8), "16-bit"),
                              ("neg", -np.ones((120, 160), np.float32), "negative depth"),
                              ("nan", np.full((120, 160), np.nan, np.float32), "NaN everywhere")]:
        d = _copy(src, tmp_path / f"depth_{name}")
        (d / "depth").mkdir(exist_ok=True)
        for i in range(8):
            f = d / "depth" / f"{i:06d}"
            if arr.dtype == np.uint8:
                cv2.imwrite(str(f) + ".png", arr)
            else:
                np.save(str(f) + ".npy", arr)
        _expect_error([d, P, f"workdir={tmp_path / ('wd' + name)}"], needle)

    malformed = _copy(src, tmp_path / "malformed")
    (malformed / "cameras.json").write_text("{not json")
    _expect_error([malformed, P, f"workdir={tmp_path / 'w6'}"], "malformed JSON")
    unknown = _copy(src, tmp_path / "unknownframe")
    doc = json.loads((unknown / "cameras.json").read_text())
    doc["frames"][0]["name"] = "999999"
    (unknown / "cameras.json").write_text(json.dumps(doc))
    _expect_error([unknown, P, f"workdir={tmp_path / 'w7'}"], "'999999'")

    _expect_error([src, "prior_dir=no-such-prior", f"workdir={tmp_path / 'w8'}"], "unknown prior")


def test_device_setting_is_checked(scene, tmp_path):
    src, prior = scene
    _expect_error([src, f"prior_dir={prior}", f"workdir={tmp_path / 'a'}", "device=tpu"],
                  "device: must be auto, cpu, cuda or cuda:<n>, got 'tpu'")
    n = torch.cuda.device_count()
    _expect_error([src, f"prior_dir={prior}", f"workdir={tmp_path / 'b'}", f"device=cuda:{n}"],
                  f"device: cuda:{n} asked for, but torch sees {n} CUDA devices")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_run_matches_the_cpu_run(scene, tmp_path):
    """Every stage on the GPU: the same reconstruction as on the CPU, up to float rounding
    (the march and Adam's sums differ in the last bits, so a few steps drift a little)."""
    src, prior = scene
    reps = {}
    for dev in ("cpu", "cuda"):
        r = _cli(src, f"prior_dir={prior}", f"workdir={tmp_path / dev}", f"device={dev}", *FAST)
        assert r.returncode == 0, r.stderr[-2000:]
        reps[dev] = json.loads((tmp_path / dev / "report.json").read_text())
    a, b = reps["cpu"]["chamfer_x1000"], reps["cuda"]["chamfer_x1000"]
    assert abs(a - b) <= 0.1 * a + 0.05, (a, b)
    ia, ib = (json.loads((tmp_path / d / "optim" / "result.json").read_text())["mean_iou_all_views"] for d in reps)
    assert abs(ia - ib) < 0.02


def test_colmap_registering_too_few_frames_is_a_clear_error(tmp_path):
    flat = tmp_path / "flat"
    (flat / "images").mkdir(parents=True)
    (flat / "masks").mkdir()
    for i in range(4):
        cv2.imwrite(str(flat / "images" / f"{i:06d}.png"), np.full((60, 80, 3), 128, np.uint8))
        cv2.imwrite(str(flat / "masks" / f"{i:06d}.png"), np.full((60, 80), 255, np.uint8))
    (flat / "cameras.json").write_text(json.dumps({"width": 80, "height": 60, "K": [70, 70, 40, 30]}))
    _expect_error([flat, f"workdir={tmp_path / 'w'}", "ingest.blur_reject=false"], "COLMAP")


def test_start_candidates_take_one_code_per_cluster():
    from pipeline.stages.optimize import start_candidates
    gen = torch.Generator().manual_seed(0)
    centres = torch.eye(8)[:4] * 5  # four clusters far apart
    codes = (centres.repeat_interleave(10, 0) + 0.1 * torch.randn(40, 8, generator=gen))[torch.randperm(40, generator=gen)]
    rows = start_candidates(codes, 4, seed=0)
    assert rows == start_candidates(codes, 4, seed=0)  # seeded
    cluster = (codes @ centres.T).argmax(1)
    assert sorted(int(cluster[r]) for r in rows) == [0, 1, 2, 3]
    for r in rows:  # each is its cluster's member nearest the cluster's mean
        members = (cluster == cluster[r]).nonzero()[:, 0]
        mean = codes[members].mean(0)
        assert r == int(members[(codes[members] - mean).norm(dim=1).argmin()])
    assert start_candidates(codes[:3], 5, seed=0) == [0, 1, 2]


def test_heading_candidates_are_the_ties_apart_from_each_other():
    from pipeline.stages.optimize import HEADING_APART, HEADING_CANDIDATES, HEADING_TIE, heading_candidates

    def h(deg, iou):
        return {"heading_deg": deg, "iou": iou}
    hyps = [h(0.0, 0.50), h(306.56, 0.6239), h(303.75, 0.6235), h(309.38, 0.6194),  # shoulders of the best
            h(315.0, 0.6199), h(337.5, 0.6161), h(326.25, 0.6134), h(90.0, 0.40)]
    got = [c["heading_deg"] for c in heading_candidates({"hypotheses": hyps})]
    assert got == [306.56, 315.0, 337.5]  # best first; 303.75 and 309.38 lie within HEADING_APART of it
    assert HEADING_CANDIDATES == 3 and HEADING_APART > 5.625 and HEADING_TIE < 0.6239 - 0.6134
    wrap = heading_candidates({"hypotheses": [h(357.19, 0.70), h(2.81, 0.699), h(180.0, 0.695)]})
    assert [c["heading_deg"] for c in wrap] == [357.19, 180.0]  # 2.81 is 5.6 degrees from 357.19
    assert len(heading_candidates({"hypotheses": [h(0.0, 0.7), h(90.0, 0.7 - 2 * HEADING_TIE)]})) == 1
    assert heading_candidates({}) == []  # align.source=given: no hypotheses


def test_tied_headings_are_fitted_and_the_lowest_loss_kept(scene, tmp_path):
    """Where align's hypotheses tie, optimize fits each a few steps from the same rays and
    starts from the one whose loss is lowest (result.json's ``headings``)."""
    from pipeline.stages.optimize import heading_candidates
    src, prior = scene
    work = tmp_path / "work"
    r = _cli(src, f"prior_dir={prior}", f"workdir={work}", *FAST, "align.headings=8", "optim.iters=2")
    assert r.returncode == 0, r.stderr[-2000:]
    init = json.loads((work / "init.json").read_text())
    tied = heading_candidates(init)
    got = json.loads((work / "optim" / "result.json").read_text())["headings"]
    assert len(tied) >= 2, [(x["heading_deg"], x["iou"]) for x in init["hypotheses"]]  # a sphere prior: all tie
    assert got["headings_deg"] == [x["heading_deg"] for x in tied]
    assert len(got["loss"]) == len(tied) and got["chosen"] == int(np.argmin(got["loss"]))
    assert len(set(np.round(got["loss"], 9))) == len(tied)  # each candidate was really fitted


def test_code_warmup_ramps_only_the_code_rate():
    from omegaconf import OmegaConf
    from dist_core.camera import Sim3
    from pipeline.stages.optimize import _optimizer, _set_lr
    code = torch.zeros(3, requires_grad=True)
    sim = Sim3.identity()
    for p in sim.parameters():
        p.requires_grad_(True)
    for warm in (0, 10):
        cfg = OmegaConf.create({"optim": {"iters": 100, "lr_final": 0.1, "code_warmup": warm,
                                          "lr_code": 0.01, "lr_sim": 0.003}})
        opt = _optimizer(cfg, code, sim)
        for it, frac in ((0, 0.0), (5, 0.5), (10, 1.0), (50, 1.0)):
            _set_lr(cfg, opt, it)
            k = 0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * it / 99))  # the cosine decay alone
            assert opt.param_groups[0]["lr"] == pytest.approx(0.01 * k * (frac if warm else 1.0))
            assert opt.param_groups[1]["lr"] == pytest.approx(0.003 * k)


def _fit_with_codes(src, tmp_path, others, *extra) -> tuple[torch.Tensor, list[str], dict]:
    """A 2-step fit of ``src`` with the small sphere prior holding training codes made from
    its code by ``others(code, generator)`` [N, L]; (the codes, the run's arguments, its
    result.json)."""
    dec, code = _fitted_small_decoder()
    codes = others(code, torch.Generator().manual_seed(1))
    dec.save(tmp_path / "prior", codes=codes)
    work = tmp_path / "work"
    args = [f"prior_dir={tmp_path / 'prior'}", f"workdir={work}", *FAST, "optim.iters=2", "optim.start_candidates=3", *extra]
    r = _cli(src, *args)
    assert r.returncode == 0, r.stderr[-2000:]
    return codes, args, json.loads((work / "optim" / "result.json").read_text())


def test_start_code_is_the_best_candidate_by_iou(scene, tmp_path):
    src, prior = scene
    # the sphere's code and 5 others
    _, _, result = _fit_with_codes(src, tmp_path, lambda c, g: torch.cat([c[None], torch.randn(5, c.numel(), generator=g)]))
    start = result["start"]
    rows, ious = start["training_rows"], start["val_iou"]
    assert rows[0] is None and len(set(rows[1:])) == 3 and all(0 <= i < 6 for i in rows[1:])
    assert len(ious) == 4 and start["chosen"] == int(np.argmax(ious))
    assert all(0 <= v <= 1 for v in ious) and len(set(np.round(ious, 6))) > 1  # the candidates differ


def test_start_code_without_masks_is_the_candidate_of_the_lowest_warp_loss(scene, tmp_path):
    """The warp alone (``observation=photometric``: the masks place the object, the fit does
    not see them): the candidates are scored by the warp's loss over the validation views,
    and the lowest wins."""
    from omegaconf import OmegaConf

    from pipeline.config import compose
    from pipeline.formats import _read_fit
    from pipeline.stages.optimize import Problem, _params, _val_photo

    src, prior = scene
    codes, args, result = _fit_with_codes(src, tmp_path, lambda c, g: torch.cat([c[None], 0.3 * torch.randn(5, c.numel(), generator=g)]),
                                          "observation=photometric", "observe.masks=given")
    work, start = tmp_path / "work", result["start"]
    rows, photo, pixels = start["training_rows"], start["val_photo"], start["val_pixels"]
    assert rows[0] is None and len(photo) == len(pixels) == 4
    ok = [i for i in range(4) if i == 0 or pixels[i] >= 0.5 * pixels[0]]
    assert start["chosen"] == min(ok, key=lambda i: photo[i]) and pixels[0] > 0
    # a candidate covering no pixel scores 0 (the warp's mean over nothing) and must not win
    assert all(photo[i] > 0 for i in ok) and len(set(np.round(photo, 6))) > 1
    # the scores are the warp's loss of each candidate and its pixels, computed again here
    cfg = OmegaConf.to_object(compose("recon", [f"input={src}", *args]))
    prob = Problem(cfg, work)
    init = _read_fit(work / "init.json")
    for row, want, n in zip(rows, photo, pixels):
        c = init.code if row is None else codes[row]
        got = _val_photo(prob, *_params(init.sim, c.float()))
        assert got[0] == pytest.approx(want, rel=1e-5) and got[1] == n


def test_start_trials_fit_the_best_candidates_and_keep_the_lowest_loss(scene, tmp_path):
    """``optim.start_trials``: the best few candidates by IoU before any step, and the mean
    code, are each fitted a few steps; the fit starts from the one whose loss over the last
    half of them is lowest, and each recorded loss is that of the same steps taken again
    here, step by step."""
    from omegaconf import OmegaConf

    from pipeline.config import compose
    from pipeline.formats import _read_fit
    from pipeline.stages.optimize import Problem, _optimizer, _params, _set_lr, tied_start

    src, prior = scene
    # spheres of other sizes, none of them the start
    codes, args, result = _fit_with_codes(src, tmp_path, lambda c, g: c[None] + 0.3 * torch.randn(6, c.numel(), generator=g),
                                          "optim.start_trials=2", "optim.start_trial_steps=4")
    work, start = tmp_path / "work", result["start"]
    before, trials = start["val_iou"], start["trials"]
    top = sorted(range(4), key=lambda i: -before[i])[:2]
    assert trials["candidates"] == top + ([] if 0 in top else [0]) and trials["steps"] == 4
    assert start["chosen"] == trials["candidates"][int(np.argmin(trials["loss"]))]
    cfg = OmegaConf.to_object(compose("recon", [f"input={src}", *args]))
    prob = Problem(cfg, work)
    init = tied_start(_read_fit(work / "init.json"), result["headings"])  # the heading the fit took
    for cand, want in zip(trials["candidates"], trials["loss"]):
        row = start["training_rows"][cand]
        c, sim = _params(init.sim, (init.code if row is None else codes[row]).float(), cfg)
        opt = _optimizer(cfg, c, sim)
        rng = np.random.default_rng(cfg.seed)
        losses = []
        for it in range(4):
            _set_lr(cfg, opt, it)
            loss = prob.loss(c, sim, *prob.sample(rng))[0]
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        assert np.mean(losses[2:]) == pytest.approx(want, rel=1e-6)
    assert len(set(np.round(trials["loss"], 9))) == len(trials["loss"])  # the starts differ


def test_killed_optimize_resumes_to_the_same_result(scene, tmp_path):
    """With every optimised quantity on (code, similarity, camera updates, photometric term)."""
    src, prior = scene
    args = [src, f"prior_dir={prior}", *FAST, "optim.iters=30", "optim.ckpt_every=3", "optim.refine_cameras=true",
            "optim.lr_cam=1e-3", "optim.w_photo=0.05", "optim.keep_best=false"]  # the last state, not the best
    ref = tmp_path / "ref"
    assert _cli(*args, f"workdir={ref}").returncode == 0
    work = tmp_path / "killed"
    proc = subprocess.Popen([str(BIN / "dist-recon"), *map(str, args), f"workdir={work}", "threads=1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = work / "optim" / "ckpt.pt"
    t0 = time.time()
    while time.time() - t0 < 240:
        if ckpt.exists() and torch.load(ckpt, weights_only=False)["it"] >= 6:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    it_at_kill = torch.load(ckpt, weights_only=False)["it"]
    assert 6 <= it_at_kill < 30 and not (work / "optimize.done.json").exists()
    assert _cli(*args, f"workdir={work}").returncode == 0
    a = json.loads((ref / "optim" / "result.json").read_text())
    b = json.loads((work / "optim" / "result.json").read_text())
    np.testing.assert_allclose(a["code"], b["code"], rtol=0, atol=1e-6)
    np.testing.assert_allclose(a["sim3"]["t"], b["sim3"]["t"], rtol=0, atol=1e-6)
    da, db = np.array(a["camera_updates"]["delta"]), np.array(b["camera_updates"]["delta"])
    assert np.abs(da).max() > 1e-4  # the cameras did move
    np.testing.assert_allclose(da, db, rtol=0, atol=1e-6)
    lines = (work / "optim" / "log.csv").read_text().splitlines()
    log = lines[0]
    assert "photo" in log and "cameras" in log
    # The stage's seconds count the steps before the kill too (the log's are cumulative).
    done = json.loads((work / "optimize.done.json").read_text())
    assert done["seconds"] >= float(lines[-1].split(",")[log.split(",").index("seconds")])
    refined = json.loads((work / "optim" / "cameras.json").read_text())
    given = json.loads((work / "cameras.json").read_text())
    assert [f["name"] for f in refined["frames"]] == [f["name"] for f in given["frames"]]
    moved = max(np.abs(np.array(f["t"]) - np.array(g["t"])).max() for f, g in zip(refined["frames"], given["frames"]))
    assert 0 < moved < 0.1


def test_colmap_poses_repeat_exactly_for_the_same_frames(tmp_path):
    """Seeded, single-threaded COLMAP: two runs on the demo's frames give the same cameras
    (with COLMAP's threads they differed by up to 0.2 units on this scene)."""
    from pipeline.config import compose
    from pipeline.stages import poses

    demo = Path(__file__).parents[1] / "examples" / "demo" / "images"
    cfg = compose("recon", overrides=[f"input={demo.parent}", f"workdir={tmp_path}"])
    frames = sorted(demo.glob("*.png"))[::2]  # 12 of the 24 frames keep the test short
    size = cv2.imread(str(frames[0])).shape[1::-1]
    centres = []
    for k in range(2):
        wd = tmp_path / f"run{k}"
        (wd / "frames").mkdir(parents=True)
        for f in frames:
            shutil.copy(f, wd / "frames" / f.name)
        got, _, pts, _ = poses.run_colmap(cfg, wd, [f.stem for f in frames], size, None)
        assert len(got) >= 8 and len(pts) > 100
        centres.append({n: -R.T @ t for n, (K, R, t) in got.items()})
    assert centres[0].keys() == centres[1].keys()
    for n in centres[0]:
        np.testing.assert_array_equal(centres[0][n], centres[1][n])


def _synthetic_model(seed: int):
    """COLMAP's own synthetic scene: 16 frames of one pinhole camera round 400 points, every
    point seen by every frame, with 0.3 px of noise on the observations -> (noisy model,
    the exact one)."""
    import pycolmap

    pycolmap.set_random_seed(seed)
    opts = pycolmap.SyntheticDatasetOptions(num_rigs=1, num_frames_per_rig=16, num_points3D=400,
                                            camera_model_id=pycolmap.CameraModelId.PINHOLE,
                                            camera_params=[800.0, 800.0, 512.0, 384.0], num_points2D_without_point3D=0)
    truth = pycolmap.synthesize_dataset(opts)
    rec = pycolmap.Reconstruction(truth)
    pycolmap.synthesize_noise(pycolmap.SyntheticNoiseOptions(point2D_stddev=0.3), rec)
    return rec, truth


def _centre_rmse(rec, truth) -> float:
    """RMS distance of ``rec``'s camera centres from ``truth``'s after a similarity, over the
    mean distance of the true centres from their centroid."""
    from pipeline.stages.evaluate import umeyama

    ids = sorted(i for i in rec.images if rec.images[i].has_pose)
    A = np.array([rec.images[i].projection_center() for i in ids])
    B = np.array([truth.images[i].projection_center() for i in ids])
    s, R, t = umeyama(A, B)
    return float(np.sqrt((np.linalg.norm(s * A @ R.T + t - B, axis=1) ** 2).mean()) / np.linalg.norm(B - B.mean(0), axis=1).mean())


def test_misregistered_frames_are_dropped_and_the_rest_adjusted_again():
    """One frame put into a wrong pose (turned 1.1 degrees, moved 0.02 units sideways: 3 px of
    error where the others have 0.35, as a flipped PnP leaves a frame on a real scene) is
    deregistered, and bundle adjustment of the rest keeps every other camera on the truth.
    (Bundle adjustment alone would pull this small a turn back; the real flips sit in a
    minimum of their own, so the wrong pose is not adjusted first.)"""
    import pycolmap

    from pipeline.stages import poses

    rec, truth = _synthetic_model(0)
    clean = pycolmap.Reconstruction(rec)
    bad = sorted(rec.frames)[5]
    T = rec.frames[bad].rig_from_world
    turn = pycolmap.Rotation3d(np.array([0.0, 0.01, 0.0, 1.0]) / np.hypot(0.01, 1.0))
    rec.frames[bad].rig_from_world = pycolmap.Rigid3d(turn * T.rotation, T.translation + np.array([0.02, 0.0, 0.0]))
    err = poses.reprojection_errors(rec)
    assert max(err.values()) > poses.MISREGISTERED_RATIO * np.median(list(err.values()))  # the case is made
    before = _centre_rmse(rec, truth)
    ba = pycolmap.BundleAdjustmentOptions(refine_focal_length=False, print_summary=False)
    dropped = poses.drop_misregistered(rec, ba)
    name = truth.images[[i for i in truth.images if truth.images[i].frame_id == bad][0]].name
    assert [d["name"] for d in dropped] == [Path(name).stem] and dropped[0]["ratio"] > poses.MISREGISTERED_RATIO
    assert rec.num_reg_images() == 15 and not rec.frames[bad].has_pose()
    after = _centre_rmse(rec, truth)
    assert after < 0.001 and after < before / 5  # 0.03% against 0.4% with the bad frame
    assert poses.drop_misregistered(clean, ba) == []  # nothing to drop in the clean model


def test_sequential_matching_closes_the_loop(tmp_path):
    """Sequential matching pairs each frame with its next few only; poses.loop_closure adds
    the first k frames against the last k (an orbit ends where it began)."""
    import pycolmap

    from pipeline.config import compose
    from pipeline.stages import poses

    demo = Path(__file__).parents[1] / "examples" / "demo" / "images"
    frames = sorted(demo.glob("*.png"))[::2]
    size = cv2.imread(str(frames[0])).shape[1::-1]
    K = json.loads((demo.parent / "cameras.json").read_text())["K"]
    matched = {}
    for loop in (0, 2):
        wd = tmp_path / f"loop{loop}"
        (wd / "frames").mkdir(parents=True)
        for f in frames:
            shutil.copy(f, wd / "frames" / f.name)
        cfg = compose("recon", overrides=[f"input={demo.parent}", f"workdir={wd}", "poses.exhaustive_max=4",
                                          "poses.overlap=2", f"poses.loop_closure={loop}"])
        poses.run_colmap(cfg, wd, [f.stem for f in frames], size, np.array(K))
        db = pycolmap.Database.open(wd / "colmap" / "database.db")
        ids = {im.name: im.image_id for im in db.read_all_images()}
        first, last = ids[frames[0].name], ids[frames[-1].name]
        near = ids[frames[1].name]
        matched[loop] = (db.exists_matches(first, last), db.exists_matches(first, near))
        db.close()
    assert matched[0] == (False, True) and matched[2] == (True, True)


def test_ingest_streams_a_video_and_keeps_the_sharpest_frame_of_each_stride_window(tmp_path):
    """stride=3 over a video whose middle frame of every three is the sharp one: those are
    kept, and the frames written are the decoded frames resized (one pass to score, one to
    write: the video is never held in memory)."""
    rng = np.random.default_rng(0)
    base = (rng.random((96, 128, 3)) * 255).astype(np.uint8)
    src = tmp_path / "vid"
    src.mkdir()
    writer = cv2.VideoWriter(str(src / "clip.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (128, 96))
    for i in range(12):
        writer.write(base if i % 3 == 1 else cv2.GaussianBlur(base, (9, 9), 3))
    writer.release()
    work = tmp_path / "w"
    r = _cli(src, f"workdir={work}", "only=ingest", "ingest.stride=3", "ingest.max_side=64", "ingest.blur_reject=false")
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads((work / "frames.json").read_text())
    assert [f["index"] for f in doc["frames"]] == [1, 4, 7, 10] and len(doc["input_names"]) == 12
    cap = cv2.VideoCapture(str(src / "clip.avi"))
    decoded = [cap.read()[1] for _ in range(12)]
    for f in doc["frames"]:
        want = cv2.resize(decoded[f["index"]], (64, 48), interpolation=cv2.INTER_AREA)
        np.testing.assert_array_equal(cv2.imread(str(work / "frames" / f"{f['name']}.png")), want)


def test_colmap_sees_larger_frames_than_the_fit_with_intrinsics_scaled_between_them(tmp_path):
    """640x480 frames: the fit gets 320x240, COLMAP's features the full 640x480 (at most
    ingest.sfm_max_side), and the poses' K is the given K at the fit's size."""
    scene = tmp_path / "scene"
    r = subprocess.run([str(BIN / "dist-sim"), "scene=handheld", f"out={scene}", "shape.category=chair", "shape.seed=0",
                        "shape.resolution=96", "scene.trajectory.frames=12", "scene.intrinsics.width=640",
                        "scene.intrinsics.height=480", "scene.intrinsics.fx=600.0"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    work = tmp_path / "w"
    for st in ("ingest", "poses"):
        r = _cli(scene, f"workdir={work}", f"only={st}", "ingest.blur_reject=false")
        assert r.returncode == 0, r.stderr[-2000:]
    assert cv2.imread(str(work / "frames_sfm" / "000000.png")).shape == (480, 640, 3)
    assert cv2.imread(str(work / "frames" / "000000.png")).shape == (240, 320, 3)
    cams = json.loads((work / "cameras.json").read_text())
    assert cams["source"] == "colmap" and (cams["width"], cams["height"]) == (320, 240) and len(cams["frames"]) >= 10
    np.testing.assert_allclose(cams["K"], [300.0, 300.0, 160.0, 120.0], rtol=0, atol=1e-9)
    r = _cli(scene, f"workdir={tmp_path / 'w2'}", "only=ingest", "ingest.sfm_max_side=320")
    assert r.returncode == 0 and not (tmp_path / "w2" / "frames_sfm").exists()  # no larger copy: frames/ serves


def test_budget_runs_each_cell_from_one_align_and_resumes(scene, tmp_path):
    """The accuracy-against-budget command: one align for every cell, a row per (rays, steps,
    seed) with the run's exact query count, and a rerun that reads the cells back."""
    from pipeline.experiments import budget

    src, prior = scene
    args = [str(src), "--grid", "64x3", "128x3", "--work", str(tmp_path / "w"), "--out", str(tmp_path / "b"), "--",
            f"prior_dir={prior}", "align.headings=2", "align.refine_rounds=0", "optim.image_side=48", "optim.val_every=2",
            "export.resolution=32", "ingest.max_frames=8", "evaluate.n_points=2000"]
    budget.main(args)
    rows = list(csv.DictReader(open(tmp_path / "b.csv")))
    assert [(r["rays"], r["steps"]) for r in rows] == [("64", "3"), ("128", "3")]
    q = [int(r["queries"]) for r in rows]
    assert 0 < q[0] < q[1]  # twice the rays, more queries (the same start, the same steps)
    inits = {(tmp_path / "w" / "runs" / f"r{r}-i3-s0" / "init.json").read_text() for r in (64, 128)}
    assert len(inits) == 1 and (tmp_path / "b.png").exists()
    stamp = (tmp_path / "w" / "runs" / "r64-i3-s0" / "report.json").stat().st_mtime_ns
    budget.main(args)  # resumed: nothing runs again
    assert (tmp_path / "w" / "runs" / "r64-i3-s0" / "report.json").stat().st_mtime_ns == stamp
    assert list(csv.DictReader(open(tmp_path / "b.csv"))) == rows
