"""Quality of a trained prior, measured by one command:

    python -m pipeline.priors.evaluate --prior models/chair [--n-test 20] [--iters 800] [--out DIR]
    python -m pipeline.priors.evaluate --compare runs/chair-8x512 runs/chair-8x256 runs/chair-6x192

Reads the prior's own ``config.yaml`` (written by ``dist-train``) for its category, held-out
seeds, validation meshes and evaluation settings, then reports Chamfer x1000
(docs/conventions.md: squared distances, mean per direction, summed; 30,000 points a side, canonical frame):

- ``test``: held-out procedural shapes, codes fitted to dense SDF samples with DeepSDF's
  reconstruction protocol (800 Adam steps at lr 5e-3, x0.1 at half, code init N(0, 0.01^2),
  8000 samples a step, clamped L1 + 1e-4 mean(z^2));
- ``validation``: the held-out real meshes, the same way (ground truth: their visible faces);
- ``train``: training shapes with their learned codes (no fitting);
- ``mean shape``: code 0 against the held-out procedural shapes (and the validation meshes),
  the yardstick.

Writes ``report.md``, ``report.json`` and ``grid.png`` (held-out ground truth beside its
reconstruction; real validation meshes too) into the prior's folder (or ``--out``), with the
validation figures per mesh folder (source) and per mesh, plus the seconds to render one
128x128 frame with the ``dist`` tracer preset.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from omegaconf import OmegaConf

import dist_core as dc

from ..pictures import shade
from . import samples as sdf_samples
from .config import EvalConfig, TrainApp
from .load import decoder_mesh
from .shapes.sources import missing_folders, resolve_sources
from .fit import name_seed, reconstruct


def render_seconds(dec: dc.Decoder, code: torch.Tensor, size: int = 128, repeats: int = 3) -> float:
    """Median seconds of one ``size`` x ``size`` frame of the prior, ``dist`` preset."""
    field, cams, cfg = dec.bind(code.detach()), dc.Camera.unit_sphere_views(size), dc.TracerConfig.preset("dist")
    times = []
    with torch.no_grad():
        for _ in range(repeats):
            t0 = time.perf_counter()
            dc.render(field, cams, cfg, silhouette=False)
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


@dataclass
class Item:
    name: str
    chamfer: float  # x1000; nan when the reconstruction has no surface
    gt: tuple[np.ndarray, np.ndarray]
    rec: tuple[np.ndarray, np.ndarray]


def _gt_points(shape, cfg: EvalConfig) -> np.ndarray:
    if hasattr(shape, "path"):  # mesh file: its visible faces, like its training samples
        return shape.surface_points(cfg.chamfer_points, seed=1)
    return dc.sample_surface(*shape.mesh(cfg.resolution), cfg.chamfer_points, seed=1)


def _chamfer(points: np.ndarray, mesh: tuple[np.ndarray, np.ndarray], n: int) -> float:
    if len(mesh[1]) == 0:
        return float("nan")
    return 1000.0 * dc.chamfer(points, dc.sample_surface(*mesh, n, seed=2))


def _stats(items: list[Item]) -> dict:
    vals = [i.chamfer for i in items]
    ok = [v for v in vals if np.isfinite(v)]
    return {"n": len(vals), "failed": len(vals) - len(ok),
            "mean": float(np.mean(ok)) if ok else None, "median": float(np.median(ok)) if ok else None,
            "per_shape": {i.name: i.chamfer for i in items}}


def evaluate(prior: str | Path, cfg: EvalConfig | None = None, cache: str | Path | None = None,
             out: str | Path | None = None,
             progress: Callable[..., None] | None = None) -> dict:
    """Evaluate the prior in ``prior`` (a dist-train output); ``cfg`` overrides its eval
    settings. Writes report.md / report.json / grid.png to ``out`` (default: ``prior``)."""
    root = Path(prior)
    app = OmegaConf.merge(OmegaConf.structured(TrainApp), OmegaConf.load(root / "config.yaml"))
    p = app.prior
    cfg = cfg or OmegaConf.to_object(p.eval)
    out = Path(out or root)
    cache = Path(cache or app.cache).expanduser()
    progress = progress or (lambda *a, **k: None)
    dec = dc.Decoder.load(root)
    names = json.loads((root / "split.json").read_text())["train"]
    clamp = float(p.training.clamp)
    missing = missing_folders(p.source)
    split = resolve_sources(p.source, with_meshes=not missing)
    samp = sdf_samples.SamplingConfig(n=cfg.samples, seed=1)  # not the training draw
    sets: dict[str, list[Item]] = {"test": [], "validation": [], "train": [], "mean shape": [],
                                   "mean shape (validation)": []}
    jobs = ([("test", s) for s in split.test[: cfg.n_test]] + [("validation", s) for s in split.validation])
    train_pick = list(range(len(names)))[:: max(1, len(names) // max(1, cfg.n_train))][: cfg.n_train]
    total = len(jobs) + len(train_pick)
    fit_seconds = []
    mean_mesh = decoder_mesh(dec, torch.zeros(dec.code_size), cfg.resolution)
    for k, (role, shape) in enumerate(jobs):
        pos, neg = sdf_samples.load(sdf_samples.cached(shape, samp, cache))
        t0 = time.perf_counter()
        # Seeded by the shape's name, not its place in the list: with job-index seeds a shape's
        # figure moved by 0.8 to 2.2 when shapes were added before it.
        code, _ = reconstruct(dec, pos, neg, cfg, clamp, seed=name_seed(shape.name))
        fit_seconds.append(time.perf_counter() - t0)
        gt_pts = _gt_points(shape, cfg)
        rec = decoder_mesh(dec, code, cfg.resolution)
        gt_mesh = shape.mesh(cfg.resolution)
        sets[role].append(Item(shape.name, _chamfer(gt_pts, rec, cfg.chamfer_points), gt_mesh, rec))
        mean_role = "mean shape" if role == "test" else "mean shape (validation)"
        sets[mean_role].append(Item(shape.name, _chamfer(gt_pts, mean_mesh, cfg.chamfer_points),
                                    gt_mesh, mean_mesh))
        progress("evaluate", k + 1, total)
    for j, i in enumerate(train_pick):
        shape = split.train[i] if i < len(split.train) and split.train[i].name == names[i] else None
        if shape is None:  # the training set is not available here (mesh folders missing)
            continue
        rec = decoder_mesh(dec, dec.codes[i], cfg.resolution)
        sets["train"].append(Item(shape.name, _chamfer(_gt_points(shape, cfg), rec, cfg.chamfer_points),
                                  shape.mesh(cfg.resolution), rec))
        progress("evaluate", len(jobs) + j + 1, total)
    code0 = dec.codes[0] if dec.codes is not None else torch.zeros(dec.code_size)
    log = _read_log(root / "log.csv")
    report = {
        "prior": str(root), "category": p.source.category,
        "decoder": dec.spec.to_specs(), "parameters": sum(x.numel() for x in dec.parameters()),
        "files_mb": round(sum(f.stat().st_size for f in root.rglob("*.pth")) / 2**20, 2),
        # What a shipped prior needs: the network and its codes, not snapshots or Adam state.
        "shipped_mb": round(sum((root / f).stat().st_size for f in (
            "specs.json", "ModelParameters/latest.pth", "LatentCodes/latest.pth")) / 2**20, 2),
        "epochs": dec.epoch, "train_minutes": log.get("train_minutes"),
        "render_seconds_128_dist": round(render_seconds(dec, code0), 3),
        "fit_seconds_per_shape": round(float(np.mean(fit_seconds)), 2) if fit_seconds else None,
        "settings": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
        "missing_mesh_folders": missing,
        "chamfer_x1000": {k: _stats(v) for k, v in sets.items()},
        # Real meshes come from several sources (e.g. old CAD chairs and IKEA's): a prior can
        # gain on one and lose on the other, so each source gets its own figures.
        "validation_by_source": {src: _stats([i for i in sets["validation"] if _source(i.name) == src])
                                 for src in sorted({_source(i.name) for i in sets["validation"]})},
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    (out / "report.md").write_text(_markdown(report))
    _grid(sets["test"][: (cfg.grid + 1) // 2] + sets["validation"][: cfg.grid // 2]
          or sets["test"][: cfg.grid], out / "grid.png")
    return report


def _source(name: str) -> str:
    """The mesh folder of a shape name (``ikea_chairs/stefan`` -> ``ikea_chairs``)."""
    return name.rpartition("/")[0] or "procedural"


def _read_log(path: Path) -> dict:
    if not path.exists():
        return {}
    rows = path.read_text().splitlines()[1:]
    if not rows:
        return {}
    last = rows[-1].split(",")
    return {"train_minutes": round(float(last[-1]) / 60, 2), "final_loss": float(last[1])}


def _markdown(r: dict) -> str:
    net = r["decoder"]["NetworkSpecs"]
    name = Path(r["prior"]).name  # the folder's name: chair_real is a prior of the category chair
    title = f"`{name}`" if name == r["category"] else f"`{name}` ({r['category']})"
    lines = [
        f"# Prior {title}: quality report",
        "",
        f"Decoder {len(net['dims'])}x{net['dims'][0]}, code {r['decoder']['CodeLength']}, "
        f"{r['parameters']:,} parameters, {r['shipped_mb']} MB shipped (specs, latest parameters "
        f"and codes; {r['files_mb']} MB with snapshots and optimizer state); "
        f"{r['epochs']} epochs in {r['train_minutes']} min of training; "
        f"one 128x128 frame with the `dist` preset: {r['render_seconds_128_dist']} s.",
        "",
        "Chamfer x1000 (squared distances, mean per direction, summed; "
        f"{r['settings']['chamfer_points']} points a side, canonical frame). Reconstruction: "
        f"{r['settings']['iters']} Adam steps from {r['settings']['samples']} SDF samples "
        f"(DeepSDF's protocol), meshes at {r['settings']['resolution']}^3.",
        "",
        "| set | shapes | mean | median |",
        "|---|---|---|---|",
    ]
    fmt = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
    for k, s in r["chamfer_x1000"].items():
        failed = f" ({s['failed']} without surface)" if s["failed"] else ""
        lines.append(f"| {k} | {s['n']}{failed} | {fmt(s['mean'])} | {fmt(s['median'])} |")
    by_source = r.get("validation_by_source") or {}
    for src, s in by_source.items():
        lines.append(f"| validation: {src} | {s['n']} | {fmt(s['mean'])} | {fmt(s['median'])} |")
    val = r["chamfer_x1000"]["validation"]["per_shape"]
    if val:
        mean_val = r["chamfer_x1000"]["mean shape (validation)"]["per_shape"]
        lines += ["", "Real validation meshes, one by one:", "",
                  "| mesh | reconstruction | mean shape |", "|---|---|---|"]
        lines += [f"| {n} | {fmt(v)} | {fmt(mean_val.get(n))} |" for n, v in val.items()]
    if r["missing_mesh_folders"]:
        lines += ["", f"Mesh folders not found here (their rows are empty): {r['missing_mesh_folders']}"]
    lines += ["", "![held-out ground truth (left) and reconstruction (right)](grid.png)", ""]
    return "\n".join(lines)


def _grid(items: list[Item], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not items:
        return
    fig, axes = plt.subplots(len(items), 2, figsize=(4, 2 * len(items)), squeeze=False)
    for row, it in zip(axes, items):
        for ax, mesh, label in zip(row, (it.gt, it.rec), ("ground truth", f"ours  CD {it.chamfer:.2f}")):
            ax.imshow(shade(*mesh), cmap="gray", vmin=0, vmax=1)
            ax.set_title(f"{it.name}\n{label}" if label == "ground truth" else label, fontsize=7)
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def compare(reports: list[dict]) -> str:
    """A Markdown table of what accuracy costs in time, one row per evaluated prior."""
    lines = ["| decoder | code | parameters | shipped MB | epochs | train min | render 128px s | "
             "held-out median | held-out mean | mean-shape median |", "|---" * 10 + "|"]
    fmt = lambda v: "n/a" if v is None else f"{v:.3f}"  # noqa: E731
    for r in reports:
        dims = r["decoder"]["NetworkSpecs"]["dims"]
        c = r["chamfer_x1000"]
        lines.append(f"| {len(dims)}x{dims[0]} | {r['decoder']['CodeLength']} | {r['parameters']:,} | "
                     f"{r['shipped_mb']} | {r['epochs']} | {r['train_minutes']} | {r['render_seconds_128_dist']} | "
                     f"{fmt(c['test']['median'])} | {fmt(c['test']['mean'])} | {fmt(c['mean shape']['median'])} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    from ..console import Bars

    ap = argparse.ArgumentParser(prog="python -m pipeline.priors.evaluate", description=__doc__.split("\n")[0])
    ap.add_argument("--prior", help="a dist-train output folder")
    ap.add_argument("--compare", nargs="+", metavar="DIR",
                    help="print the accuracy/time table of evaluated priors (their report.json) and exit")
    ap.add_argument("--n-test", type=int, help="held-out procedural shapes (default: config)")
    ap.add_argument("--n-train", type=int, help="training shapes (default: config)")
    ap.add_argument("--iters", type=int, help="reconstruction steps (default: config, 800)")
    ap.add_argument("--samples", type=int, help="dense SDF samples per shape")
    ap.add_argument("--resolution", type=int, help="marching-cubes grid")
    ap.add_argument("--cache", help="sample cache (default: the prior's)")
    ap.add_argument("--out", help="report folder (default: the prior's)")
    ap.add_argument("--threads", type=int, help="torch threads")
    a = ap.parse_args(argv)
    if a.compare:
        print(compare([json.loads((Path(d) / "report.json").read_text()) for d in a.compare]))
        return
    if not a.prior:
        ap.error("--prior or --compare is required")
    if a.threads:
        torch.set_num_threads(a.threads)
    app = OmegaConf.merge(OmegaConf.structured(TrainApp), OmegaConf.load(Path(a.prior) / "config.yaml"))
    cfg = OmegaConf.to_object(app.prior.eval)
    over = {k: v for k, v in (("n_test", a.n_test), ("n_train", a.n_train), ("iters", a.iters),
                              ("samples", a.samples), ("resolution", a.resolution)) if v is not None}
    cfg = replace(cfg, **over)
    with Bars() as bars:
        rep = evaluate(a.prior, cfg, a.cache, a.out, bars.update)
    print(_markdown(rep))


if __name__ == "__main__":
    main()
