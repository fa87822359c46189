"""The quality table's arithmetic: medians, ratios, and a mode that did not run."""
from pathlib import Path

import pytest

from pipeline.experiments.quality import real_table, shape_counts, table


def _run(cat, mode, chamfer, seconds, used=40):
    return {"category": cat, "mode": mode, "chamfer_x1000": chamfer, "seconds": seconds, "frames_used": used, "frames": 40}


def _fake_tools(calls: list, sim_seconds: float = 0.0):
    """A stand-in for quality's ``_run``: dist-sim writes a scene's meta.json (after
    ``sim_seconds``), dist-recon a report.json; each command is appended to ``calls``."""
    import json
    import threading
    import time

    lock = threading.Lock()

    def run(cmd, log):
        with lock:
            calls.append(cmd)
        out = Path(next(a for a in cmd if a.startswith(("out=", "workdir="))).split("=", 1)[1])
        out.mkdir(parents=True, exist_ok=True)
        if Path(cmd[0]).name == "dist-sim":
            time.sleep(sim_seconds)
            (out / "meta.json").write_text("{}")
        else:
            stages = {"optimize": {"mean_iou": 0.9}, "poses": {"frames_used": 40}, "ingest": {"frames": 40}}
            (out / "report.json").write_text(json.dumps({"chamfer_x1000": 1.0, "stages": stages}))
        return 0

    return run


def test_table_medians_and_ratios():
    runs = [_run("chair", "true cameras", c, s) for c, s in ((0.2, 100), (0.6, 300), (1.0, 200))]
    runs += [_run("chair", "COLMAP", c, 400, used=u) for c, u in ((0.9, 40), (0.3, 38), (0.66, 40))]
    row = table(runs, {"chair": [0.1, 0.3, 0.5]}).splitlines()[2]
    assert row == "| chair | 3 | 0.300 | 0.600 | 2.00x | 0.660 | 1.10x | 200 / 400 | 118/120 |"


def test_table_with_one_mode_says_n_a_for_the_other():
    row = table([_run("car", "true cameras", 0.5, 90)], {"car": [0.25]}).splitlines()[2]
    assert row == "| car | 1 | 0.250 | 0.500 | 2.00x | n/a | n/a | 90 / n/a | n/a |"


def test_shape_counts_one_for_all_or_one_each():
    assert shape_counts(["chair", "plane", "car"], [5]) == {"chair": 5, "plane": 5, "car": 5}
    assert shape_counts(["chair", "plane", "car"], [10, 5, 5]) == {"chair": 10, "plane": 5, "car": 5}
    with pytest.raises(ValueError, match="one per category"):
        shape_counts(["chair", "plane", "car"], [10, 5])


def test_overrides_after_the_double_dash_go_to_the_runs():
    from pipeline.experiments.common import split_overrides

    assert split_overrides(["--n", "3", "--", "threads=1", "optim.iters=5"]) == (["--n", "3"], ["threads=1", "optim.iters=5"])
    assert split_overrides(["--n", "3"]) == (["--n", "3"], [])
    assert split_overrides(["--"]) == ([], [])


def test_real_meshes_get_rows_of_their_own():
    runs = [_run("chair", "true cameras", 0.4, 100), _run("chair", "true cameras", 0.8, 100)]
    real = [dict(_run("chair", m, c, 150), shape=name, real=True, mean_iou=0.9)
            for name, m, c in (("ikea_chairs/stefan", "true cameras", 1.5), ("ikea_chairs/stefan", "COLMAP", 3.0),
                               ("chairs/ChairArms4", "true cameras", 6.0))]
    rows = table(runs + real, {"chair": [0.2, 0.4], "chair (real)": [1.0, 1.0]}).splitlines()[2:]
    assert rows[0].startswith("| chair | 2 | 0.300 | 0.600 | 2.00x |")
    assert rows[1].startswith("| chair (real) | 2 | 1.000 | 3.750 | 3.75x | 3.000 | 0.80x |")
    ceil = {("chair", "ikea_chairs/stefan"): 1.0, ("chair", "chairs/ChairArms4"): 2.0}
    per = real_table(runs + real, ceil).splitlines()[2:]
    assert per == ["| ikea_chairs/stefan | 1.000 | 1.500 | 1.50x | 3.000 | 3.00x | 0.900 |",
                   "| chairs/ChairArms4 | 2.000 | 6.000 | 3.00x | n/a | n/a | 0.900 |"]
    # a second prior of the category: its own rows, named, against its own ceiling
    other = [dict(r, category="chair_real", chamfer_x1000=r["chamfer_x1000"] / 2) for r in real[:1]]
    per = real_table(runs + real + other, {**ceil, ("chair_real", "ikea_chairs/stefan"): 0.5}).splitlines()[2:]
    assert per[0].startswith("| ikea_chairs/stefan (chair) | 1.000 | 1.500 | 1.50x |")
    assert per[2] == "| ikea_chairs/stefan (chair_real) | 0.500 | 0.750 | 1.50x | n/a | n/a | 0.900 |"


def test_another_prior_of_a_category_shares_its_scenes_not_its_runs(tmp_path):
    """``--categories chair_real``: the held-out shapes are chairs (the generator's category),
    named as in the chair prior's report, simulated into the same scene folders as ``chair``'s,
    and reconstructed into run folders of their own."""
    from pipeline.experiments.common import held_out
    from pipeline.experiments.quality import _run_dir, _tag

    mine, stock = held_out("chair_real", 2, tmp_path, real=False), held_out("chair", 2, tmp_path, real=False)
    assert [(s.prior, s.category, s.name) for s in mine] == [("chair_real", "chair", "chair-10000"),
                                                             ("chair_real", "chair", "chair-10001")]
    assert mine[0].sim == stock[0].sim == ["shape.category=chair", "shape.seed=10000"]
    assert _tag(mine[0], "COLMAP") == _tag(stock[0], "COLMAP") == "chair-10000-intrinsics"
    assert _run_dir(stock[0], "COLMAP", tmp_path) == tmp_path / "runs" / "chair-10000-intrinsics"
    assert _run_dir(mine[0], "COLMAP", tmp_path) == tmp_path / "runs" / "chair_real" / "chair-10000-intrinsics"


def test_a_masks_variant_starts_from_the_observe_stage_and_resumes(tmp_path, monkeypatch):
    """``--variant``: its runs are copies of the scene's stages up to observe (so the masks are
    the same ones), its figures are kept apart from the default's, and a rerun reads them back."""
    from pipeline.experiments import masks

    base = tmp_path / "runs" / "s"
    for f in ("ingest.done.json", "observe.done.json", "observe/masks.npy", "optimize.done.json", "optim/ckpt.pt",
              "init.json", "iou.json", "report.json", "mesh.ply"):
        (base / f).parent.mkdir(parents=True, exist_ok=True)
        (base / f).write_text("{}")
    calls = []

    def fit(scene, run, category, which, log, overrides):
        calls.append((run.name, which, tuple(overrides)))
        assert (run / "observe" / "masks.npy").exists() and (run / "ingest.done.json").exists()
        assert not (run / "optim").exists() and not (run / "optimize.done.json").exists()
        assert not (run / "report.json").exists() and not (run / "mesh.ply").exists()  # not the default's
        return {"chamfer_x1000": 2.0 if which == "estimate" else 1.0}

    monkeypatch.setattr(masks, "_fit", fit)
    # The scene's result as iou.json holds it once the default's fits ran: not the variant's.
    res = {"tag": "s", "category": "chair", "mean_iou": 0.9, "recon": {"estimated": {"chamfer_x1000": 9.0},
                                                                       "true": {"chamfer_x1000": 9.0}}}
    out = masks.reconstruct(res, tmp_path, "sp", ["observation=silhouette_photometric"])
    assert calls == [("s-sp", "estimate", ("observation=silhouette_photometric",)),
                     ("s-true-sp", "given", ("observation=silhouette_photometric",))]
    assert masks._ratio(out) == 2.0 and (base / "iou-sp.json").exists()
    assert (base / "iou.json").read_text() == "{}"  # the default's figures untouched
    assert masks.reconstruct(res, tmp_path, "sp", ["observation=silhouette_photometric"]) == out and len(calls) == 2


def test_masks_sides_run_one_fit_and_a_rerun_adds_the_other(tmp_path, monkeypatch):
    """``--sides estimated``: only that fit runs; the table shows it without a ratio; a later
    run for both sides keeps it and fits the true masks alone."""
    from argparse import Namespace

    from pipeline.experiments import masks

    (tmp_path / "runs" / "s").mkdir(parents=True)
    calls = []

    def fit(scene, run, category, which, log, overrides):
        calls.append(which)
        return {"chamfer_x1000": 3.0 if which == "estimate" else 2.0}

    monkeypatch.setattr(masks, "_fit", fit)
    res = {"tag": "s", "scene": "pmo_ground", "category": "chair", "mean_iou": 0.9, "min_iou": 0.8,
           "observe_seconds": 1.0}
    one = masks.reconstruct(res, tmp_path, sides=("estimated",))
    assert calls == ["estimate"] and masks._ratio(one) is None
    args = Namespace(scenes=["pmo_ground"], categories=["chair"], n=1, cameras="given", reconstruct=True,
                     sides=["estimated"], only=None, out="o", variant="", overrides=[])
    assert "| s | 0.900 | n/a | 3.000 | n/a |" in masks.table([one], args)
    both = masks.reconstruct(res, tmp_path)
    assert calls == ["estimate", "given"] and masks._ratio(both) == 1.5


def test_masks_a_failed_fit_is_tried_again_on_a_rerun(tmp_path, monkeypatch):
    """A side whose dist-recon failed is kept as failed in iou.json, and the next run fits it
    again (handheld table 10004's export failed once; its kept failure hid the fit for good)."""
    from pipeline.experiments import masks

    (tmp_path / "runs" / "s").mkdir(parents=True)
    calls, ok = [], []

    def fit(scene, run, category, which, log, overrides):
        calls.append(which)
        return {"chamfer_x1000": 3.0} if which == "given" or ok else {"failed": "dist-recon estimate"}

    monkeypatch.setattr(masks, "_fit", fit)
    res = {"tag": "s", "category": "chair", "mean_iou": 0.9}
    first = masks.reconstruct(res, tmp_path)
    assert calls == ["estimate", "given"] and masks._ratio(first) is None
    ok.append(True)
    again = masks.reconstruct(res, tmp_path)
    assert calls == ["estimate", "given", "estimate"] and masks._ratio(again) == 1.0


def test_two_priors_reaching_one_scene_at_once_simulate_it_once(tmp_path, monkeypatch):
    """Jobs of ``chair`` and ``chair_real`` side by side on the same scene: one dist-sim, two
    dist-recon runs into their own folders."""
    from concurrent.futures import ThreadPoolExecutor

    from pipeline.experiments import quality
    from pipeline.experiments.common import Shape

    calls = []
    # the simulation long enough for the other job to arrive meanwhile
    monkeypatch.setattr(quality, "_run", _fake_tools(calls, sim_seconds=0.3))
    shapes = [Shape(p, "chair", "chair-10000", ["shape.category=chair", "shape.seed=10000"]) for p in ("chair", "chair_real")]
    with ThreadPoolExecutor(2) as pool:
        res = list(pool.map(lambda sh: quality.one(sh, "true cameras", tmp_path, []), shapes))
    assert sorted(Path(c[0]).name for c in calls) == ["dist-recon", "dist-recon", "dist-sim"]
    assert [r["category"] for r in res] == ["chair", "chair_real"] and all("error" not in r for r in res)
    assert (tmp_path / "runs" / "chair_real" / "chair-10000-given" / "quality.json").exists()


def test_a_prior_folder_runs_by_prior_dir_and_is_named_by_its_folder(tmp_path, monkeypatch):
    """``--categories runs/mine`` (a dist-train folder): its config and report are read from the
    folder, dist-recon gets ``prior_dir=<the folder, absolute>`` (a shipped name keeps
    ``prior=<name>``), and its runs and table rows carry the folder's name."""
    import json
    import shutil

    from pipeline.experiments import quality
    from pipeline.experiments.common import held_out, prior_figures
    from pipeline.priors.load import MODELS

    folder = tmp_path / "priors" / "mine"
    shutil.copytree(MODELS / "chair_real", folder)
    rep = json.loads((folder / "report.json").read_text())
    rep["chamfer_x1000"]["test"]["per_shape"]["chair-10000"] = 0.125  # so its figures are told from chair_real's
    (folder / "report.json").write_text(json.dumps(rep))
    assert prior_figures(str(folder))["ceiling"]["chair-10000"] == 0.125
    mine = held_out(str(folder), 1, tmp_path, real=False)[0]
    stock = held_out("chair_real", 1, tmp_path, real=False)[0]
    assert (mine.prior_name, mine.category, mine.name) == ("mine", "chair", "chair-10000")
    assert mine.prior_override() == f"prior_dir={folder.resolve()}" and stock.prior_override() == "prior=chair_real"

    cmds = []
    monkeypatch.setattr(quality, "_run", _fake_tools(cmds))
    r = quality.one(mine, "true cameras", tmp_path / "work", [])
    recon = next(c for c in cmds if Path(c[0]).name == "dist-recon")
    assert f"prior_dir={folder.resolve()}" in recon and not any(a.startswith("prior=") for a in recon)
    assert r["category"] == "mine"
    assert (tmp_path / "work" / "runs" / "mine" / "chair-10000-given" / "quality.json").exists()
