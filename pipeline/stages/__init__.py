"""The reconstruction's stages, in the order they run, and the loop that runs them.

Each stage module follows ``contract``: ``NAME``, ``KEY_FIGURE``, ``run(cfg, workdir,
progress=None) -> StageResult``. ``evaluate`` comes last and reports on the others.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import torch

from ..errors import InputError
from ..formats import write_run_log
from . import align, evaluate, export, ingest, observe, optimize, poses
from .contract import StageResult, reset

REGISTRY = (ingest, poses, observe, align, optimize, export, evaluate)
NAMES = tuple(s.NAME for s in REGISTRY)


def reconstruct(cfg, progress_for: Callable[[str], Callable] | None = None) -> list[StageResult]:
    """Run the stages of ``cfg`` (a ``ReconConfig``) in order in ``cfg.workdir``: all, or
    ``cfg.only``; those in ``cfg.force`` from the start even when done. ``progress_for(name)``
    gives a stage its progress callback. Returns what each stage did."""
    workdir = Path(cfg.workdir)
    bad = [s for s in [*cfg.force, *([cfg.only] if cfg.only else [])] if s not in NAMES]
    if bad:
        raise InputError("force/only", f"unknown stage {bad[0]!r}; stages: {', '.join(NAMES)}")
    if workdir.exists() and not workdir.is_dir():
        raise InputError(workdir, "is a file, not a folder (give another workdir=)")
    try:
        workdir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(workdir, f"cannot be made ({e.strerror})") from None
    log = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "input": str(Path(cfg.input).resolve()),
           "torch_threads": torch.get_num_threads(), "stages": {}}
    write_run_log(workdir, log)  # first of all: the default work dir of another input is told apart by it
    results = []
    for stage in REGISTRY:
        if cfg.only and stage.NAME != cfg.only:
            continue
        if stage.NAME in cfg.force:
            reset(workdir, stage)
        if stage is evaluate:
            write_run_log(workdir, log)
        res = stage.run(cfg, workdir, progress_for(stage.NAME) if progress_for else None)
        log["stages"][stage.NAME] = {"seconds": round(res.seconds, 2), "ran": res.ran}
        results.append(res)
    return results
