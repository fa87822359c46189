"""``dist-recon VIDEO_DIR [hydra overrides]``: video (or frames) of an object -> mesh.

Stages, each skipped when its outputs exist for the same settings (force=[stage,...] reruns
one, only=<stage> runs one alone), all under the work dir (default outputs/<VIDEO_DIR name>):

  ingest    frames/ + frames.json       decode, stride, resize, blur rejection
  poses     cameras.json                given cameras.json / COLMAP model / transforms.json, else pycolmap
  observe   observe/                    masks and depth, checked and normalised
  align     init.json                   initial similarity from the visual hull, up, best heading
  optimize  optim/                      shape code + similarity by DIST rendering (resumes if killed)
  export    mesh.ply, mesh_canonical.ply, overlays/
  evaluate  report.json, report.md      Chamfer against gt/ when present; timings per stage

Common overrides: prior=chair (or a folder)  optim.iters=200  optim.renderer=fast|dist
  optim.image_side=96  ingest.max_frames=40  observe.depth_keep=10%  seed=0
  poses.threads=1 (COLMAP: seeded and repeatable; -1 uses every core, runs then differ)
  optim.start_candidates=24 (start from the best training code)  optim.w_miss=2
  optim.code_warmup=30 (the code's rate ramps up while the similarity settles; README)
Sweeps: -m optim.iters=100,200 (Hydra multirun; hydra/launcher=joblib runs jobs in parallel).
Bad input gets one line naming the file and exit code 2; finished stages stay on disk.
"""
from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from . import CONFIG_DIR
from . import align, evaluate, export, ingest, observe, optimize, poses
from .stage import STAGES, InputError

console = Console(stderr=True)
MODULES = {name: globals()[name] for name in STAGES}  # the modules imported above, in stage order
OmegaConf.register_new_resolver("basename", lambda p: Path(str(p)).resolve().name, replace=True)


def _key_figure(name: str, summary: dict) -> str:
    keys = {"ingest": "frames", "poses": "frames_used", "observe": "mask_fraction", "align": "best_iou",
            "optimize": "mean_iou", "export": "faces"}
    v = summary.get(keys[name])
    return f"{keys[name]}={v:.4g}" if isinstance(v, float) else f"{keys[name]}={v}"


def reconstruct(cfg: DictConfig) -> dict:
    """Run the stages in order; returns report.json's content."""
    workdir = Path(cfg.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    force = set(cfg.force or [])
    unknown = force - set(STAGES) - {"evaluate"}
    if unknown or (cfg.only and cfg.only not in STAGES and cfg.only != "evaluate"):
        raise InputError("force/only", f"unknown stage {sorted(unknown or {cfg.only})[0]!r}; stages: {', '.join(STAGES)}, evaluate")
    timings, rows = {}, []
    for name, mod in MODULES.items():
        if cfg.only and name != cfg.only:
            continue
        marker = workdir / f"{name}.done.json"
        if name in force:
            marker.unlink(missing_ok=True)
            for f in getattr(mod, "RESUME_FILES", ()):  # forced means from the start, not resumed
                (workdir / f).unlink(missing_ok=True)
        before = marker.read_text() if marker.exists() else None
        t0 = time.perf_counter()
        if name == "optimize":
            with Progress(TextColumn("optimize"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.description}"),
                          TimeElapsedColumn(), console=console, transient=True) as bar:
                task = bar.add_task("", total=cfg.optim.iters)
                summary = mod.run(cfg, workdir, lambda i, n, r: bar.update(task, completed=i, description=f"loss {r['loss']:.4f} IoU {r['iou']:.3f}"))
        else:
            with console.status(f"{name}..."):
                summary = mod.run(cfg, workdir)
        dt = time.perf_counter() - t0
        ran = marker.read_text() != before
        timings[name] = dt if ran else None
        rows.append((name, f"{dt:.1f}" if ran else "done before", _key_figure(name, summary)))
    report = evaluate.run(cfg, workdir, timings) if not cfg.only or cfg.only == "evaluate" else {}
    table = Table(title=f"dist-recon {escape(str(cfg.input))}")
    for col in ("stage", "seconds", "key figure"):
        table.add_column(col)
    for row in rows:
        table.add_row(*row)
    console.print(table)
    if report:
        cd = report["chamfer_x1000"]
        # soft_wrap: paths must stay whole to be copied.
        console.print(f"Chamfer x1000: {'n/a (no gt/)' if cd is None else f'{cd:.3f}'}", soft_wrap=True)
        console.print(f"mesh:   {escape(str(workdir / 'mesh.ply'))}", soft_wrap=True, highlight=False)
        console.print(f"report: {escape(str(workdir / 'report.md'))}", soft_wrap=True, highlight=False)
    return report


@hydra.main(version_base=None, config_path=str(CONFIG_DIR), config_name="recon")
def _app(cfg: DictConfig) -> None:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            reconstruct(cfg)
    except InputError as e:
        console.print(f"dist-recon: error: {escape(str(e))}", style="red", soft_wrap=True, highlight=False)
        sys.exit(2)


def main() -> None:
    argv = sys.argv[1:]
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        sys.exit(0 if argv else 2)
    if "=" not in argv[0] and not argv[0].startswith("-"):
        video_dir = Path(argv[0])
        if not video_dir.is_dir():
            console.print(f"dist-recon: error: {escape(str(video_dir))}: no such directory", style="red", highlight=False,
                          soft_wrap=True)
            sys.exit(2)
        argv = [f"input={video_dir.resolve()}"] + argv[1:]
    # Rendering work per call is small; extra intra-op threads only spin against other processes.
    torch.set_num_threads(1)
    sys.argv = [sys.argv[0]] + argv
    _app()
