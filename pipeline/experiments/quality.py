"""The pipeline's quality table, measured by one command:

    python -m pipeline.experiments.quality [--categories chair plane car] [--n 10 5 5] [--out docs/quality]
                               [--work outputs/quality] [-- dist-recon overrides ...]

For each prior named in ``--categories`` (a category's own, ``chair``, another prior of it,
``chair_real``, or a prior folder from ``dist-train`` with its ``report.json``, named in the
table by the folder's name), the first ``--n`` held-out seeds (``<prior>/config.yaml``,
``source.test_seeds``: shapes the prior never saw) and, with ``--real``, its real validation
meshes (``source.meshes[].validation``: real CAD meshes it never trained on, normalised as it
saw them) are simulated as ``--scene`` scenes
(default ``pmo_ground``: Lin et al.'s 72-view orbits, textured, over photo backgrounds, on
a textured ground plane; plain ``pmo`` gives COLMAP too little to register) and
reconstructed twice by ``dist-recon``: with the true cameras given, and with the cameras
hidden (intrinsics only) so that COLMAP finds the poses. Both modes see the same images.
Reported per category: the median Chamfer x1000 of each mode, the median seconds per video, and, as the ceiling, the prior's own median for the
same shapes reconstructed from dense SDF samples (``<prior>/report.json``).

Runs go to ``--work`` and are resumable (finished stages are skipped); two priors of one
category share the scenes there and keep their runs apart (``runs/<tag>`` for the category's
own prior, ``runs/<prior>/<tag>`` for another). The table goes to
``<out>.md`` and every figure to ``<out>.json``.
"""
from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from ..formats import read_report
from .common import Shape, fmt as _f, held_out, median as _median, prior_figures, run_logged as _run, split_overrides, tool as _bin

MODES = {"true cameras": "given", "COLMAP": "intrinsics"}  # mode -> the scene's cameras setting
# One lock per scene: two priors of a category (chair, chair_real) in one run share each
# scene, and their jobs may reach it at once; the second waits for the first's simulation.
_SCENE_LOCKS: defaultdict[str, threading.Lock] = defaultdict(threading.Lock)


def _tag(shape: Shape, mode: str) -> str:
    """A run's name: its scene and work folder under ``--work`` (``chair-10000-given``,
    ``ikea_chairs-stefan-given``)."""
    return f"{shape.tag}-{MODES[mode]}"


def _run_dir(shape: Shape, mode: str, work: Path) -> Path:
    """A run's work folder: ``runs/<tag>`` for the category's own prior, ``runs/<prior>/<tag>``
    for another prior of the category (``chair_real``), which shares the scene."""
    sub = () if shape.prior == shape.category else (shape.prior_name,)
    return work.joinpath("runs", *sub, _tag(shape, mode))


def one(shape: Shape, mode: str, work: Path, overrides: list[str], scene_name: str = "pmo_ground") -> dict:
    """Simulate (once) and reconstruct one scene; the figures of its report.json."""
    tag, prior = _tag(shape, mode), shape.prior_name
    scene, run = work / "scenes" / tag, _run_dir(shape, mode, work)
    done = run / "quality.json"
    if done.exists():
        return json.loads(done.read_text())
    with _SCENE_LOCKS[str(scene)]:
        if not (scene / "meta.json").exists():
            scene.parent.mkdir(parents=True, exist_ok=True)
            rc = _run([_bin("dist-sim"), f"scene={scene_name}", f"out={scene}", *shape.sim,
                       f"scene.cameras={MODES[mode]}"], work / "scenes" / f"{tag}.log")
            if rc:
                return {"run": tag, "error": f"dist-sim exited {rc} (see {work / 'scenes' / f'{tag}.log'})"}
    run.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rc = _run([_bin("dist-recon"), str(scene), shape.prior_override(), f"workdir={run}", *overrides],
              run / "dist-recon.log")
    seconds = time.perf_counter() - t0
    if rc:
        return {"run": tag, "error": f"dist-recon exited {rc} (see {run / 'dist-recon.log'})", "seconds": seconds}
    rep = read_report(run)
    # "category" holds the prior's name (the table's row), the category itself for its own prior
    res = {"run": tag, "category": prior, "shape": shape.name, "real": shape.real,
           "mode": mode, "seconds": round(seconds, 1),
           "chamfer_x1000": rep["chamfer_x1000"], "camera_centre_rmse_relative": rep.get("camera_centre_rmse_relative"),
           "mean_iou": rep["stages"]["optimize"].get("mean_iou"),
           "frames_used": rep["stages"]["poses"].get("frames_used"),
           "frames": rep["stages"]["ingest"].get("frames")}
    done.write_text(json.dumps(res, indent=1))
    return res


def _group(category: str, real: bool) -> str:
    """A shape's table row: its category, apart for the real meshes."""
    return category + (" (real)" if real else "")


def table(results: list[dict], ceilings: dict[str, list[float]]) -> str:
    """The medians per row of ``ceilings`` (``chair``, ``chair (real)``, ...)."""
    f = _f
    ratio = lambda a, b: f"{a / b:.2f}x" if a and b else "n/a"  # noqa: E731
    lines = ["| category | shapes | ceiling (dense SDF) | true cameras | ratio to ceiling | COLMAP | "
             "ratio to true cameras | seconds per video (true / COLMAP) | COLMAP frames registered |",
             "|---" * 9 + "|"]
    for group, ceil in ceilings.items():
        by = {m: [r for r in results if "category" in r and _group(r["category"], r.get("real", False)) == group and r.get("mode") == m] for m in MODES}
        med = {m: _median([r["chamfer_x1000"] for r in by[m] if r.get("chamfer_x1000") is not None]) for m in MODES}
        sec = {m: _median([r["seconds"] for r in by[m]]) for m in MODES}
        c = _median(ceil)
        true, col = med["true cameras"], med["COLMAP"]
        reg = sum(r["frames_used"] for r in by["COLMAP"]), sum(r["frames"] for r in by["COLMAP"])
        lines.append(f"| {group} | {len(by['true cameras']) or len(by['COLMAP'])} | {f(c)} | {f(true)} | "
                     f"{ratio(true, c)} | {f(col)} | {ratio(col, true)} | "
                     f"{f(sec['true cameras'], 0)} / {f(sec['COLMAP'], 0)} | "
                     f"{f'{reg[0]}/{reg[1]}' if by['COLMAP'] else 'n/a'} |")
    return "\n".join(lines)


def real_table(results: list[dict], ceiling_of: dict[tuple[str, str], float]) -> str:
    """One row per real mesh and prior: its ceiling (``ceiling_of``, by (prior, shape name)), each
    mode's Chamfer and the ratio to the ceiling (the targets: median ratio <= 1.3x, none above 3x).
    A row names its prior when the runs hold more than one."""
    f = _f
    real = [r for r in results if r.get("real")]
    if not real:
        return ""
    lines = ["| shape | ceiling (dense SDF) | true cameras | ratio | COLMAP | ratio | mean IoU (true) |",
             "|---" * 7 + "|"]
    keys = list(dict.fromkeys((r["category"], r["shape"]) for r in real))
    several = len({k[0] for k in keys}) > 1
    for key in keys:
        by = {r["mode"]: r for r in real if (r["category"], r["shape"]) == key}
        ceil = ceiling_of.get(key)
        cell = lambda m: by[m]["chamfer_x1000"] if m in by else None  # noqa: E731
        rat = lambda v: f"{v / ceil:.2f}x" if v is not None and ceil else "n/a"  # noqa: E731
        lines.append(f"| {key[1]}{f' ({key[0]})' if several else ''} | {f(ceil)} | {f(cell('true cameras'))} | "
                     f"{rat(cell('true cameras'))} | {f(cell('COLMAP'))} | {rat(cell('COLMAP'))} | "
                     f"{f(by.get('true cameras', {}).get('mean_iou'))} |")
    return "\n".join(lines)


def shape_counts(categories: list[str], n: list[int]) -> dict[str, int]:
    """Held-out shapes per category from ``--n``: one count for every category, or one each."""
    if len(n) not in (1, len(categories)):
        raise ValueError(f"--n takes one count or one per category ({len(categories)}), got {len(n)}")
    return dict(zip(categories, n * len(categories) if len(n) == 1 else n))


def main(argv: list[str] | None = None) -> None:
    from ..console import Bars, say

    argv = sys.argv[1:] if argv is None else argv
    own, overrides = split_overrides(argv)
    ap = argparse.ArgumentParser(prog="python -m pipeline.experiments.quality", description=__doc__.split("\n")[0])
    ap.add_argument("--categories", nargs="+", default=["chair", "plane", "car"])
    ap.add_argument("--n", type=int, nargs="+", default=[5],
                    help="held-out shapes per category: one count for all, or one per --categories entry")
    ap.add_argument("--real", action="store_true",
                    help="also the prior's real validation meshes (a row of their own per category)")
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    ap.add_argument("--scene", default="pmo_ground", help="scene preset (configs/scene/)")
    ap.add_argument("--jobs", type=int, default=1, help="reconstructions run side by side")
    ap.add_argument("--report-only", action="store_true", help="tabulate the finished runs; run nothing")
    ap.add_argument("--work", default="outputs/quality")
    ap.add_argument("--out", default="docs/quality")
    a = ap.parse_args(own)
    try:
        counts = shape_counts(a.categories, a.n)
    except ValueError as e:
        ap.error(str(e))
    work = Path(a.work)
    shapes = {cat: held_out(cat, counts[cat], work, real=a.real) for cat in a.categories}
    jobs = [(sh, mode) for cat in a.categories for sh in shapes[cat] for mode in a.modes]
    results = []
    with Bars(transient=False) as bars, ThreadPoolExecutor(max(1, a.jobs)) as pool:
        if a.report_only:  # shapes finished in every mode only, so the modes compare like with like
            jobs = [j for j in jobs if all((_run_dir(j[0], m, work) / "quality.json").exists() for m in a.modes)]
        futures = [pool.submit(one, *j, work, overrides, a.scene) for j in jobs]
        for fut in futures:  # in submission order, so the table's order does not depend on timing
            r = fut.result()
            results.append(r)
            bars.advance("quality", total=len(jobs))
            say(f"{r['run']}: " + (r["error"] if "error" in r else
                f"Chamfer x1000 {r['chamfer_x1000']:.3f}, {r['seconds']:.0f} s, "
                f"{r['frames_used']}/{r['frames']} frames posed"))
    # the ceiling (the prior's dense-sample fit, its report.json) over the shapes that ran,
    # one row per category and source
    fits = {cat: prior_figures(cat)["ceiling"] for cat in a.categories}
    ran = {(j[0].prior_name, j[0].name): j[0] for j in jobs}  # keyed as the results name them
    ceiling_of = {k: fits[sh.prior][k[1]] for k, sh in ran.items() if k[1] in fits[sh.prior]}
    ceilings: dict[str, list[float]] = {}
    for k, sh in ran.items():
        ceilings.setdefault(_group(sh.prior_name, sh.real), []).extend([ceiling_of[k]] if k in ceiling_of else [])
    md = table(results, ceilings)
    if (per := real_table(results, ceiling_of)):
        md += "\n\nReal validation meshes, one by one:\n\n" + per
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = "python -m pipeline.experiments.quality " + " ".join(argv)
    out.with_suffix(".md").write_text(f"<!-- made by: {cmd} -->\n{md}\n")
    out.with_suffix(".json").write_text(json.dumps({"command": cmd, "ceilings": ceilings, "runs": results}, indent=1))
    print(md)


if __name__ == "__main__":
    main()
