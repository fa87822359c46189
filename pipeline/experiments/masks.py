"""How good the estimated masks are, by one command:

    python -m pipeline.experiments.masks [--scenes handheld pmo_ground] [--categories chair table car]
                                         [--n 5] [--cameras given|intrinsics] [--out docs/masks] [--work outputs/masks]
                                         [--reconstruct [--variant NAME -- dist-recon overrides ...]]

For each scene preset, category and the first ``--n`` held-out seeds of its prior
(``source.test_seeds``), the simulator makes the scene (``--cameras given``: the true cameras,
so the masks alone are measured; ``intrinsics``: COLMAP finds the poses first, as for a
phone clip), and ``dist-recon``'s ingest, poses and observe stages run with
``observe.masks=estimate``; the estimate is compared with the simulator's masks (IoU per view,
at the ingested size). Resumable: a finished scene is read back from ``<work>/runs/<tag>/iou.json``.
Writes ``<out>.md`` (means per preset and category, and overall) and ``<out>.json``.

``--reconstruct``: each scene is also reconstructed twice, from the estimated masks (the same
run, every stage after observe) and from the simulator's masks (``<tag>-true``), and the
table gives both Chamfers x1000 and their ratio (the issue's target: at most 1.3x).
``--variant NAME -- overrides``: the two reconstructions run with those ``dist-recon``
overrides instead (``observation=silhouette_photometric``, say), in ``<tag>-NAME`` and
``<tag>-true-NAME``, each started from a copy of the scene's ingest, poses and observe stages,
so the masks are the same ones; the figures go to ``iou-NAME.json``.
``--sides estimated`` (or ``true``): only that fit (a variant's control, say); a rerun adds
the other. ``--jobs``: scenes side by side (one thread each).
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
from omegaconf import OmegaConf

from ..formats import read_cameras, read_mask
from ..priors.load import MODELS
from .common import fmt, median, run_logged, split_overrides, tool


def _scene_tag(scene_name: str, category: str, seed: int) -> str:
    """A scene's name, as ``--only`` takes it (``handheld-chair-10000``)."""
    return f"{scene_name}-{category}-{seed:05d}"


def one(scene_name: str, category: str, seed: int, cameras: str, work: Path) -> dict:
    tag = f"{_scene_tag(scene_name, category, seed)}-{cameras}"
    scene, run = work / "scenes" / tag, work / "runs" / tag
    done = run / "iou.json"
    if done.exists():
        return json.loads(done.read_text())
    if not (scene / "meta.json").exists():
        rc = run_logged([tool("dist-sim"), f"scene={scene_name}", f"out={scene}", f"shape.category={category}",
                         f"shape.seed={seed}", f"scene.cameras={cameras}"], work / "logs" / f"{tag}.log")
        if rc:
            raise SystemExit(f"dist-sim failed for {tag}: see {work / 'logs' / (tag + '.log')}")
    t0 = time.perf_counter()
    for stage in ("ingest", "poses", "observe"):
        rc = run_logged([tool("dist-recon"), str(scene), f"prior={category}", f"workdir={run}", f"only={stage}",
                         "observe.masks=estimate", "threads=1"], work / "logs" / f"{tag}.log")
        if rc:
            res = {"tag": tag, "scene": scene_name, "category": category, "seed": seed, "failed": stage}
            done.parent.mkdir(parents=True, exist_ok=True)
            done.write_text(json.dumps(res))
            return res
    seconds = json.loads((run / "observe.done.json").read_text()).get("seconds")
    est = np.load(run / "observe" / "masks.npy")
    cams = read_cameras(run / "cameras.json")
    H, W = est.shape[1:]
    truth = np.stack([cv2.resize((read_mask(scene / "masks" / f"{n}.png") > 0).astype(np.uint8), (W, H),
                                 interpolation=cv2.INTER_AREA) > 0 for n in cams.names])
    iou = [float((a & b).sum() / max((a | b).sum(), 1)) for a, b in zip(est, truth)]
    res = {"tag": tag, "scene": scene_name, "category": category, "seed": seed, "cameras": cameras,
           "views": len(iou), "mean_iou": float(np.mean(iou)), "min_iou": float(np.min(iou)), "iou": iou,
           "observe_seconds": seconds, "wall_seconds": round(time.perf_counter() - t0, 1)}
    done.write_text(json.dumps(res))
    return res


def _fit(scene: Path, run: Path, category: str, masks: str, log: Path, overrides: list[str]) -> dict:
    """One whole ``dist-recon`` of ``scene`` with ``observe.masks=masks``: its figures."""
    rc = run_logged([tool("dist-recon"), str(scene), f"prior={category}", f"workdir={run}", f"observe.masks={masks}",
                     "threads=1", *overrides], log)
    if rc or not (run / "report.json").exists():
        return {"failed": f"dist-recon {masks}"}
    rep = json.loads((run / "report.json").read_text())
    return {"chamfer_x1000": rep["chamfer_x1000"], "chamfer_acc": rep["chamfer_acc_x1000"],
            "chamfer_comp": rep["chamfer_comp_x1000"], "fit_iou": rep["stages"]["optimize"].get("mean_iou")}


# What a variant's run folder keeps of the scene's first run: the stages up to observe (not
# the first run's mesh and report either, which sat there as the variant's until its fit ended).
_LATER = {"init.json", "optim", "align.done.json", "optimize.done.json", "export.done.json", "evaluate.done.json",
          "mesh.ply", "mesh_canonical.ply", "overlays", "report", "report.json", "report.md"}


def _seed_run(src: Path, dst: Path) -> None:
    """``dst`` as a copy of ``src``'s ingest, poses and observe stages (once; a rerun resumes)."""
    if src.is_dir() and not dst.exists():
        shutil.copytree(src, dst, ignore=lambda d, names: [n for n in names if Path(d) == src and n in _LATER])


def reconstruct(res: dict, work: Path, variant: str = "", overrides: list[str] = (),
                sides: tuple[str, ...] = ("estimated", "true")) -> dict:
    """``res`` with the Chamfers of the fits from the estimated and (or) the true masks
    (``sides``; kept in ``iou.json``, or ``iou-<variant>.json``, so a rerun reads them back
    and adds only the sides it lacks)."""
    if "mean_iou" not in res:
        return res
    tag = res["tag"]
    scene, log = work / "scenes" / tag, work / "logs" / f"{tag}.log"
    kept = work / "runs" / tag / (f"iou-{variant}.json" if variant else "iou.json")
    if kept.exists():
        res = json.loads(kept.read_text())
    elif variant:  # ``res`` is the scene's iou.json: the default's fits are not the variant's
        res = {k: v for k, v in res.items() if k not in ("recon", "overrides")}
    recon = dict(res.get("recon", {}))
    todo = [k for k in sides if k not in recon or "failed" in recon[k]]  # a failed fit is tried again
    if not todo:
        return res
    runs = {"estimated": work / "runs" / tag, "true": work / "runs" / f"{tag}-true"}
    if variant:
        runs = {k: r.with_name(f"{r.name}-{variant}") for k, r in runs.items()}
    for k in todo:
        if variant:
            _seed_run(work / "runs" / tag, runs[k])
        recon[k] = _fit(scene, runs[k], res["category"], "estimate" if k == "estimated" else "given", log,
                        list(overrides))
    res = {**res, "recon": recon, **({"overrides": list(overrides)} if variant else {})}
    kept.write_text(json.dumps(res))
    return res


def _ratio(r: dict) -> float | None:
    e, t = (r.get("recon", {}).get(k, {}).get("chamfer_x1000") for k in ("estimated", "true"))
    return e / t if e is not None and t else None


def _groups(rows: list[dict], args):
    """(preset, label, rows) per preset: one group per category, then the preset's scenes of
    every category (``**all**``: what the targets ask); empty groups left out."""
    for s in args.scenes:
        for label, cats in [(c, {c}) for c in args.categories] + [("**all**", set(args.categories))]:
            g = [r for r in rows if r["scene"] == s and r["category"] in cats]
            if g:
                yield s, label, g


def _variant_args(args) -> str:
    if not getattr(args, "variant", ""):
        return ""
    return f" --variant {args.variant} -- {' '.join(args.overrides)}"


def table(rows: list[dict], args) -> str:
    ok = [r for r in rows if "mean_iou" in r]
    lines = ["# Estimated masks against the simulator's", "",
             f"`python -m pipeline.experiments.masks --scenes {' '.join(args.scenes)} --categories "
             f"{' '.join(args.categories)} --n {args.n} --cameras {args.cameras}"
             f"{' --reconstruct' if getattr(args, 'reconstruct', False) else ''}"
             f"{' --sides ' + ' '.join(args.sides) if len(getattr(args, 'sides', ())) == 1 else ''}"
             f"{' --only ' + ' '.join(args.only) if getattr(args, 'only', None) else ''} --out {args.out}{_variant_args(args)}`", "",
             "Mean over views of the IoU with the true mask, per scene, then the mean of the scenes.", "",
             "| preset | category | scenes | mean IoU | worst scene | worst view |", "|---|---|---|---|---|---|"]
    for s, label, g in _groups(ok, args):
        lines.append(f"| {s} | {label} | {len(g)} | {fmt(np.mean([r['mean_iou'] for r in g]))} | "
                     f"{fmt(min(r['mean_iou'] for r in g))} | {fmt(min(r['min_iou'] for r in g))} |")
    fits = [r for r in ok if _ratio(r) is not None]
    if fits:
        how = f"with `{' '.join(args.overrides)}`" if getattr(args, "overrides", None) else "with dist-recon's defaults"
        lines += ["", f"Reconstructed (`--reconstruct`: every stage after observe, {how}) from the estimated "
                      "and from the true masks: median Chamfer x1000 of the scenes, and the median of their ratios "
                      "(target: at most 1.3).", "",
                  "| preset | category | scenes | true masks | estimated | ratio of medians | median ratio | worst ratio |",
                  "|---|---|---|---|---|---|---|---|"]
        for s, label, g in _groups(fits, args):
            ch = {k: median([r["recon"][k]["chamfer_x1000"] for r in g]) for k in ("true", "estimated")}
            ratios = [_ratio(r) for r in g]
            lines.append(f"| {s} | {label} | {len(g)} | {fmt(ch['true'])} | {fmt(ch['estimated'])} | "
                         f"{fmt(ch['estimated'] / ch['true'], 2)} | {fmt(median(ratios), 2)} | {fmt(max(ratios), 2)} |")
    some = [r for r in ok if r.get("recon")]  # with --sides, one side may be all there is
    if some:
        def cf(r, k):
            return fmt(r["recon"].get(k, {}).get("chamfer_x1000"))
        lines += ["", "| scene | masks IoU | true masks | estimated | ratio |", "|---|---|---|---|---|"]
        lines += [f"| {r['tag']} | {fmt(r['mean_iou'])} | {cf(r, 'true')} | {cf(r, 'estimated')} | "
                  f"{fmt(_ratio(r), 2)} |" for r in some]
    if ok:
        lines += ["", f"All {len(ok)} scenes: mean IoU **{fmt(np.mean([r['mean_iou'] for r in ok]))}**, "
                      f"median observe stage {fmt(float(np.median([r['observe_seconds'] for r in ok])), 1)} s "
                      f"(one thread)."]
    failed = [(r["tag"], r["failed"]) for r in rows if "failed" in r]
    failed += [(r["tag"], f["failed"]) for r in rows for f in r.get("recon", {}).values() if "failed" in f]
    if failed:
        lines += ["", "Failed: " + ", ".join(f"{tag} ({what})" for tag, what in failed)]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    own, overrides = split_overrides(argv)
    ap = argparse.ArgumentParser(prog="python -m pipeline.experiments.masks", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", nargs="+", default=["handheld", "pmo_ground"])
    ap.add_argument("--categories", nargs="+", default=["chair", "table", "car"])
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--cameras", choices=["given", "intrinsics"], default="given")
    ap.add_argument("--out", default="docs/masks")
    ap.add_argument("--work", default="outputs/masks")
    ap.add_argument("--reconstruct", action="store_true", help="also reconstruct from estimated and from true masks")
    ap.add_argument("--variant", default="", help="name of the dist-recon overrides given after --: the "
                                                  "reconstructions run with them, in runs of their own")
    ap.add_argument("--sides", nargs="+", choices=["estimated", "true"], default=["estimated", "true"],
                    help="with --reconstruct, the fits to run: from the estimated masks, the true ones, or both")
    ap.add_argument("--only", nargs="+", default=None, metavar="TAG",
                    help="of those scenes, only these (<preset>-<category>-<seed>, e.g. handheld-chair-10000)")
    ap.add_argument("--jobs", type=int, default=1, help="scenes side by side (one thread each)")
    args = ap.parse_args(own)
    if overrides and not args.variant:
        ap.error("overrides after -- need --variant NAME (their runs and figures are kept apart)")
    args.overrides = overrides
    cells = []
    for c in args.categories:
        seeds = list(OmegaConf.load(MODELS / c / "config.yaml").prior.source.test_seeds)
        seeds = list(range(seeds[0], seeds[1])) if len(seeds) == 2 else seeds  # a [start, stop) range
        cells += [(s, c, int(seed)) for s in args.scenes for seed in seeds[: args.n]]
    if args.only:
        cells = [cl for cl in cells if _scene_tag(*cl) in args.only]

    def cell(job):
        res = one(*job, args.cameras, Path(args.work))
        res = reconstruct(res, Path(args.work), args.variant, overrides, tuple(args.sides)) if args.reconstruct else res
        print(f"{res['tag']}: {fmt(res.get('mean_iou'))}"
              + (f", Chamfer ratio {fmt(_ratio(res), 2)}" if _ratio(res) is not None else ""), flush=True)
        return res

    with ThreadPoolExecutor(max(1, args.jobs)) as pool:  # each cell runs its own processes
        rows = list(pool.map(cell, cells))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text(table(rows, args))
    out.with_suffix(".json").write_text(json.dumps(rows, indent=1))
    print(table(rows, args))


if __name__ == "__main__":
    main()
