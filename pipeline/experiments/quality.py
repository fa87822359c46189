"""The pipeline's quality table, measured by one command:

    python -m pipeline.experiments.quality [--categories chair plane car] [--n 10 5 5] [--out docs/quality]
                               [--work outputs/quality] [-- dist-recon overrides ...]

For each category, the first ``--n`` held-out seeds of its prior (``models/<cat>/config.yaml``,
``source.test_seeds``: shapes the prior never saw) are simulated as ``--scene`` scenes
(default ``pmo_ground``: Lin et al.'s 72-view orbits, textured, over photo backgrounds, on
a textured ground plane; plain ``pmo`` gives COLMAP too little to register) and
reconstructed twice by ``dist-recon``: with the true cameras given, and with the cameras
hidden (intrinsics only) so that COLMAP finds the poses. Both modes see the same images.
Reported per category: the median Chamfer x1000 of each mode, the median seconds per video, and, as the ceiling, the prior's own median for the
same shapes reconstructed from dense SDF samples (``models/<cat>/report.json``).

Runs go to ``--work`` and are resumable (finished stages are skipped); the table goes to
``<out>.md`` and every figure to ``<out>.json``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from omegaconf import OmegaConf

from ..formats import read_report
from ..priors.load import MODELS
from .common import fmt as _f, median as _median, prior_figures, run_logged as _run, tool as _bin

MODES = {"true cameras": "given", "COLMAP": "intrinsics"}  # mode -> the scene's cameras setting


def _tag(category: str, seed: int, mode: str) -> str:
    """A run's name: its scene and work folder under ``--work``."""
    return f"{category}-{seed:05d}-{MODES[mode]}"


def one(category: str, seed: int, mode: str, work: Path, overrides: list[str], scene_name: str = "pmo_ground") -> dict:
    """Simulate (once) and reconstruct one scene; the figures of its report.json."""
    tag = _tag(category, seed, mode)
    scene, run = work / "scenes" / tag, work / "runs" / tag
    done = run / "quality.json"
    if done.exists():
        return json.loads(done.read_text())
    if not (scene / "meta.json").exists():
        scene.parent.mkdir(parents=True, exist_ok=True)
        rc = _run([_bin("dist-sim"), f"scene={scene_name}", f"out={scene}", f"shape.category={category}",
                   f"shape.seed={seed}", f"scene.cameras={MODES[mode]}"], work / "scenes" / f"{tag}.log")
        if rc:
            return {"run": tag, "error": f"dist-sim exited {rc} (see {work / 'scenes' / f'{tag}.log'})"}
    run.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rc = _run([_bin("dist-recon"), str(scene), f"prior={category}", f"workdir={run}", *overrides],
              run / "dist-recon.log")
    seconds = time.perf_counter() - t0
    if rc:
        return {"run": tag, "error": f"dist-recon exited {rc} (see {run / 'dist-recon.log'})", "seconds": seconds}
    rep = read_report(run)
    res = {"run": tag, "category": category, "seed": seed, "mode": mode, "seconds": round(seconds, 1),
           "chamfer_x1000": rep["chamfer_x1000"], "camera_centre_rmse_relative": rep.get("camera_centre_rmse_relative"),
           "frames_used": rep["stages"]["poses"].get("frames_used"),
           "frames": rep["stages"]["ingest"].get("frames")}
    done.write_text(json.dumps(res, indent=1))
    return res


def ceiling(category: str, seeds: list[int]) -> list[float]:
    """The prior's dense-sample reconstructions of these held-out shapes (its report.json)."""
    per = prior_figures(category)["ceiling"]
    return [per[f"{category}-{s:05d}"] for s in seeds if f"{category}-{s:05d}" in per]


def table(results: list[dict], ceilings: dict[str, list[float]]) -> str:
    f = _f
    ratio = lambda a, b: f"{a / b:.2f}x" if a and b else "n/a"  # noqa: E731
    lines = ["| category | shapes | ceiling (dense SDF) | true cameras | ratio to ceiling | COLMAP | "
             "ratio to true cameras | seconds per video (true / COLMAP) | COLMAP frames registered |",
             "|---" * 9 + "|"]
    for cat, ceil in ceilings.items():
        by = {m: [r for r in results if r.get("category") == cat and r.get("mode") == m] for m in MODES}
        med = {m: _median([r["chamfer_x1000"] for r in by[m] if r.get("chamfer_x1000") is not None]) for m in MODES}
        sec = {m: _median([r["seconds"] for r in by[m]]) for m in MODES}
        c = _median(ceil)
        true, col = med["true cameras"], med["COLMAP"]
        reg = sum(r["frames_used"] for r in by["COLMAP"]), sum(r["frames"] for r in by["COLMAP"])
        lines.append(f"| {cat} | {len(by['true cameras']) or len(by['COLMAP'])} | {f(c)} | {f(true)} | "
                     f"{ratio(true, c)} | {f(col)} | {ratio(col, true)} | "
                     f"{f(sec['true cameras'], 0)} / {f(sec['COLMAP'], 0)} | "
                     f"{f'{reg[0]}/{reg[1]}' if by['COLMAP'] else 'n/a'} |")
    return "\n".join(lines)


def shape_counts(categories: list[str], n: list[int]) -> dict[str, int]:
    """Held-out shapes per category from ``--n``: one count for every category, or one each."""
    if len(n) not in (1, len(categories)):
        raise ValueError(f"--n takes one count or one per category ({len(categories)}), got {len(n)}")
    return dict(zip(categories, n * len(categories) if len(n) == 1 else n))


def main(argv: list[str] | None = None) -> None:
    from ..console import Bars, say

    argv = sys.argv[1:] if argv is None else argv
    overrides = argv[argv.index("--") + 1:] if "--" in argv else []
    ap = argparse.ArgumentParser(prog="python -m pipeline.experiments.quality", description=__doc__.split("\n")[0])
    ap.add_argument("--categories", nargs="+", default=["chair", "plane", "car"])
    ap.add_argument("--n", type=int, nargs="+", default=[5],
                    help="held-out shapes per category: one count for all, or one per --categories entry")
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    ap.add_argument("--scene", default="pmo_ground", help="scene preset (configs/scene/)")
    ap.add_argument("--jobs", type=int, default=1, help="reconstructions run side by side")
    ap.add_argument("--report-only", action="store_true", help="tabulate the finished runs; run nothing")
    ap.add_argument("--work", default="outputs/quality")
    ap.add_argument("--out", default="docs/quality")
    a = ap.parse_args(argv[: argv.index("--")] if "--" in argv else argv)
    try:
        counts = shape_counts(a.categories, a.n)
    except ValueError as e:
        ap.error(str(e))
    work = Path(a.work)
    ceilings, jobs = {}, []
    for cat in a.categories:
        cfg = OmegaConf.load(MODELS / cat / "config.yaml")
        lo, hi = cfg.prior.source.test_seeds
        seeds = list(range(lo, hi))[: counts[cat]]
        ceilings[cat] = ceiling(cat, seeds)
        jobs += [(cat, seed, mode) for seed in seeds for mode in a.modes]
    results = []
    with Bars(transient=False) as bars, ThreadPoolExecutor(max(1, a.jobs)) as pool:
        if a.report_only:  # shapes finished in every mode only, so the modes compare like with like
            jobs = [j for j in jobs if all((work / "runs" / _tag(j[0], j[1], m) / "quality.json").exists() for m in a.modes)]
        futures = [pool.submit(one, *j, work, overrides, a.scene) for j in jobs]
        for fut in futures:  # in submission order, so the table's order does not depend on timing
            r = fut.result()
            results.append(r)
            bars.advance("quality", total=len(jobs))
            say(f"{r['run']}: " + (r["error"] if "error" in r else
                f"Chamfer x1000 {r['chamfer_x1000']:.3f}, {r['seconds']:.0f} s, "
                f"{r['frames_used']}/{r['frames']} frames posed"))
    if a.report_only:  # the ceiling over the same shapes as the runs
        ran = {(r["category"], r["seed"]) for r in results if "category" in r}
        ceilings = {c: ceiling(c, sorted(sd for cc, sd in ran if cc == c)) for c in ceilings}
    md = table(results, ceilings)
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = "python -m pipeline.experiments.quality " + " ".join(argv)
    out.with_suffix(".md").write_text(f"<!-- made by: {cmd} -->\n{md}\n")
    out.with_suffix(".json").write_text(json.dumps({"command": cmd, "ceilings": ceilings, "runs": results}, indent=1))
    print(md)


if __name__ == "__main__":
    main()
