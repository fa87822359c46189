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

Input: VIDEO_DIR holds a video (*.mp4|*.mov|*.avi|*.mkv) or images/, and masks/ (PNG, nonzero
= object, the frames' file stems) and/or depth/; optional cameras.json, gt/ (docs/conventions.md).

Common overrides: prior=chair (or prior_dir=<folder>)  optim.iters=200  optim.tracer.preset=fast|dist
  optim.image_side=96  ingest.max_frames=40  observe.depth_keep=10%  seed=0
  poses.threads=1 (COLMAP: seeded and repeatable; -1 uses every core, runs then differ)
  optim.start_candidates=24 (start from the best training code)  optim.w_miss=2
  optim.code_warmup=30 (the code's rate ramps up while the similarity settles)
  optim.refine_cameras=true (per-camera pose updates; export and evaluate use them)
  threads=1 (torch threads; default: what a launcher leaves the job, else every core)
  observation=silhouette|depth|silhouette_depth|photometric|silhouette_photometric (what the
    fit compares with; default: the masks and depth the input has, and beside masks without
    depth DIST's colour warp at optim.w_photo=0.03)
  method=deepsdf (DeepSDF's fit to the depth points)
  method=lin (a Lin et al.-style photometric mesh fit; lin.w_mask=1 adds the silhouette;
    lin.variant=vertices frees the vertices)
  align.source=given align.init_file=gt/sim3.json (the placement known: one view is enough)
  optim.freeze_code=true optim.freeze_sim=true optim.refine_cameras=true (cameras from a fixed shape)
Sweeps (Hydra multirun; a job's folder is named by the overrides that vary, and a rerun of a
killed sweep finishes only what is missing):
  dist-recon VIDEO_DIR -m optim.iters=100,200 threads=1
  dist-recon VIDEO_DIR -m observe.depth_keep=dense,10%,100 hydra/launcher=joblib hydra.launcher.n_jobs=2
  hydra/launcher=submitit_slurm on a cluster (docs/reconstruction.md, "Sweeps").
Every key with its type and default: pipeline/config.py. Bad input gets one line naming the
file and exit code 2; finished stages stay on disk.
"""
from __future__ import annotations

import hashlib
import re
import sys
import warnings
from pathlib import Path

import hydra
import torch
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException
from rich.markup import escape
from rich.table import Table

from . import CONFIG_DIR
from .config import ReconConfig, compose
from .console import Bars, console, error, say
from .errors import InputError
from .formats import read_run_log
from .stages import REGISTRY, reconstruct

def default_workdir(video_dir: str) -> str:
    """``outputs/<input folder name>``, unless a run of another input with the same folder name
    is there (its ``run.json`` says which): then ``outputs/<name>-<hash of the path>``, so the
    second input never overwrites the first. Hydra re-reads its run dir as a config value, so
    a "$" in the name would start an interpolation: it becomes "_"."""
    path = Path(str(video_dir)).resolve()
    name = path.name.replace("$", "_")
    base = Path("outputs") / name
    try:
        there = read_run_log(base).get("input")
    except InputError:  # a damaged run.json: whose it was is unknown
        there = None
    if there is None and base.exists() and any(base.iterdir()) and not (base / "run.json").exists():
        there = str(path)  # a work dir from before run.json named its input: take it as this one's
    if there in (None, str(path)):
        return str(base)
    return f"{base}-{hashlib.sha1(str(path).encode()).hexdigest()[:8]}"


OmegaConf.register_new_resolver("basename", lambda p: Path(str(p)).resolve().name.replace("$", "_"), replace=True)
OmegaConf.register_new_resolver("default_workdir", default_workdir, replace=True)
# A sweep job's folder name from its overrides: one folder, whatever the values hold.
OmegaConf.register_new_resolver("slug", lambda s: str(s).replace("/", "_").replace("$", "_") or "default", replace=True)
KEY_FIGURES = {s.NAME: s.KEY_FIGURE for s in REGISTRY}


def _figure(name: str, summary: dict) -> str:
    k = KEY_FIGURES[name]
    v = summary.get(k)
    return f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"


def run(cfg: ReconConfig) -> None:
    """The stages with progress bars, then the summary table and where the outputs are."""
    with Bars() as bars:
        results = reconstruct(cfg, bars.reporter)
    table = Table(title=f"dist-recon {escape(str(cfg.input))}")
    for col in ("stage", "seconds", "key figure"):
        table.add_column(col)
    for r in results:
        table.add_row(r.name, f"{r.seconds:.1f}" if r.ran else "done before", _figure(r.name, r.summary))
    console.print(table)
    for r in results:
        for w in r.summary.get("warnings", []):
            console.print(f"warning: {escape(w)}", style="yellow", soft_wrap=True, highlight=False)
    if results and results[-1].name == "evaluate":
        cd = results[-1].summary["chamfer_x1000"]
        workdir = Path(cfg.workdir)
        say(f"Chamfer x1000: {'n/a (no gt/)' if cd is None else f'{cd:.3f}'}")
        say(f"mesh:   {workdir / 'mesh.ply'}")
        say(f"report: {workdir / 'report.md'}")


@hydra.main(version_base=None, config_path=str(CONFIG_DIR), config_name="recon")
def _app(cfg: DictConfig) -> None:
    try:
        recon: ReconConfig = OmegaConf.to_object(cfg)
        recon.check()
        torch.set_num_threads(recon.torch_threads())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            run(recon)
    except InputError as e:
        error("dist-recon", str(e))
        sys.exit(2)
    except OmegaConfBaseException as e:  # a value the schema accepts but cannot convert
        error("dist-recon", str(e).splitlines()[0])
        sys.exit(2)


_NOISE = ("To append", "full_key", "reference_type", "object_type", "Set the environment", "Config search path",
          "provider=", "Available options")


def config_error(e: Exception) -> str:
    """Hydra's and OmegaConf's multi-line config errors as one line naming the key."""
    msg = "\n".join(str(x) for x in (e, e.__cause__) if x is not None)
    if (m := re.search(r"Could not find 'prior/([^']*)'", msg)):
        known = sorted(p.stem for p in (CONFIG_DIR / "prior").glob("*.yaml"))
        return f"prior={m.group(1)}: unknown prior (one of: {', '.join(known)}; or prior_dir=<a folder with specs.json>)"
    lines = [ln.strip() for ln in msg.splitlines() if ln.strip() and not ln.strip().startswith(_NOISE)
             and not ln.startswith("\t")]
    return " ".join(lines[:2])


def check_config(overrides: list[str]) -> None:
    """Compose the config once before Hydra runs, so that a misspelt key, a wrong type or an
    unknown group option is one line and exit code 2 instead of Hydra's report."""
    try:
        compose("recon", [o for o in overrides if not o.startswith(("hydra.", "hydra/", "-"))])
    except (HydraException, OmegaConfBaseException) as e:
        error("dist-recon", config_error(e))
        sys.exit(2)


def hydra_quote(value: str) -> str:
    """``value`` as a quoted Hydra override value, so that any legal path works (spaces,
    non-ASCII, ``, = ' [ ${``): Hydra unescapes backslashes only before a quote or the end."""
    value = re.sub(r"(\\*)'", lambda m: m.group(1) * 2 + "\\'", value)
    value = re.sub(r"(\\+)$", lambda m: m.group(1) * 2, value)
    return "'" + value.replace("${", "\\${") + "'"


def _name_jobs_by_what_varies(overrides: list[str]) -> str:
    """The override naming each sweep job's folder by the keys it sweeps only (outputs/
    <input>-multirun/optim.iters=100): the settings every job shares stay out of the name."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides([o for o in overrides if not o.startswith("hydra")])
    except HydraException as e:
        error("dist-recon", config_error(e))
        sys.exit(2)
    fixed = sorted({o.key_or_group for o in parsed if not o.is_sweep_override()}
                   | {"input", "workdir", "prior_dir", "threads", "force", "only"})
    return f"hydra.job.config.override_dirname.exclude_keys=[{','.join(fixed)}]"


def _run_dir_is_workdir(overrides: list[str]) -> list[str]:
    """``hydra.run.dir`` set to a given ``workdir=``, so that Hydra's own files (``.hydra/``,
    ``cli.log``) go there too instead of into an ``outputs/<input name>`` the run never uses.
    Left alone where Hydra could not make that folder (a file there, no permission: the run's
    own check then says so in one line) or where the value holds "$" (an interpolation)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    given = [o for o in overrides if o.startswith("workdir=")]
    if not given or any(o.startswith("hydra.run.dir=") for o in overrides):
        return []
    try:
        value = OverridesParser.create().parse_override(given[-1]).value()
    except HydraException:
        return []  # check_config has reported it already
    if not isinstance(value, str) or "$" in value:
        return []
    try:
        Path(value).mkdir(parents=True, exist_ok=True)
    except OSError:
        return []
    return [f"hydra.run.dir={hydra_quote(value)}"]


def main() -> None:
    argv = sys.argv[1:]
    if not argv or argv[0] in ("-h", "--help"):
        print(__doc__)
        sys.exit(0 if argv else 2)
    if not argv[0].startswith("-") and ("=" not in argv[0] or Path(argv[0]).is_dir()):  # a folder may hold "="
        video_dir = Path(argv[0])
        if not video_dir.is_dir():
            error("dist-recon", f"{video_dir}: no such directory")
            sys.exit(2)
        argv = [f"input={hydra_quote(str(video_dir.resolve()))}"] + argv[1:]
    # Hydra's parser wants its flags before the overrides.
    sweep = [a for a in argv if a in ("-m", "--multirun")]
    argv = sweep + [a for a in argv if a not in sweep]
    if sweep:  # a sweep's values (a=1,2) are checked in each of its jobs
        argv.append(_name_jobs_by_what_varies(argv[len(sweep):]))
    else:
        check_config(argv)
        argv += _run_dir_is_workdir(argv)
    sys.argv = [sys.argv[0]] + argv
    try:
        _app()
    except KeyboardInterrupt:
        error("dist-recon", "interrupted; finished stages are kept, and a rerun resumes")
        sys.exit(130)
