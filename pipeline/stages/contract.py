"""The stage contract: what every reconstruction stage is and how it is skipped.

A stage is a module with ``NAME``, ``KEY_FIGURE`` (the summary entry the CLI's table shows),
optionally ``RESUME_FILES`` (what ``force`` deletes so that it starts over instead of
resuming), and ``run(cfg, workdir, progress=None) -> StageResult``. It reads the files the
stages before it wrote (through ``pipeline.formats``) and writes its own; :func:`cached`
records ``<stage>.done.json`` with the hash of everything its outputs depend on, so a rerun
with the same inputs and settings skips it (hloc style) and ``force`` reruns it.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from omegaconf import DictConfig, OmegaConf

from ..errors import InputError
from ..formats import read_json, write_json


@dataclass
class StageResult:
    """What a stage did: its summary (also in ``<stage>.done.json`` and the report), whether
    it ran (False: its outputs were there for the same key) and its seconds this time."""

    name: str
    summary: dict
    ran: bool
    seconds: float


def settings_hash(*parts: Any) -> str:
    """Stable hash of config sections (dataclasses, DictConfig, dicts, strings)."""
    def plain(p):
        if isinstance(p, DictConfig):
            return OmegaConf.to_container(p, resolve=True)
        if dataclasses.is_dataclass(p) and not isinstance(p, type):
            return dataclasses.asdict(p)
        return p

    norm = [plain(p) for p in parts]
    return hashlib.sha1(json.dumps(norm, sort_keys=True, default=str).encode()).hexdigest()[:16]


def marker(workdir: Path, name: str) -> Path:
    return Path(workdir) / f"{name}.done.json"


def reset(workdir: Path, stage) -> None:
    """Forget that ``stage`` ran, and what it would resume from."""
    marker(workdir, stage.NAME).unlink(missing_ok=True)
    for f in getattr(stage, "RESUME_FILES", ()):
        (Path(workdir) / f).unlink(missing_ok=True)


def _marker_doc(workdir: Path, name: str) -> dict | None:
    """A stage's done marker, or None where there is none or it is damaged (a kill while the
    file was written before writes were atomic, or an edit): the stage then runs again."""
    try:
        return read_json(marker(workdir, name))
    except InputError:
        return None


def done_summary(workdir: Path, name: str) -> dict | None:
    """The summary a finished stage recorded (without its key), or None."""
    doc = _marker_doc(workdir, name)
    return None if doc is None else {k: v for k, v in doc.items() if k != "key"}


def done_key(workdir: Path, name: str) -> str:
    """The key a finished stage recorded: what a later stage's own key builds on."""
    doc = _marker_doc(workdir, name)
    if doc is None or "key" not in doc:
        raise InputError(Path(workdir), f"stage {name} has not finished here (run the stages in order: "
                                        f"drop only=, or run only={name} first)")
    return str(doc["key"])


def input_text(workdir: Path, rel: str, made_by: str) -> str:
    """The text of an earlier stage's output (for a key): an InputError, not a traceback,
    when that stage has not run here."""
    try:
        return (Path(workdir) / rel).read_text()
    except FileNotFoundError:
        raise InputError(Path(workdir) / rel, f"missing: stage {made_by} has not run here (drop only=, or run "
                                              f"only={made_by} first)") from None


def cached(workdir: Path, name: str, key: str, outputs: list[str], compute: Callable[[], dict],
           intact: Callable[[], bool] | None = None) -> StageResult:
    """Skip when ``<name>.done.json`` holds ``key``, every path of ``outputs`` (relative to the
    work dir) exists and ``intact()`` (the stage's own check of its outputs) holds; else
    ``compute()`` (which writes the outputs and returns the summary; an entry ``warnings``,
    a list of lines, is shown to the user; an entry ``earlier_seconds``, the time a resumed
    stage spent before it was interrupted, is added to its seconds) and record it with ``key``."""
    workdir = Path(workdir)
    doc = _marker_doc(workdir, name)
    if doc is not None and doc.get("key") == key and all((workdir / o).exists() for o in outputs) \
            and (intact is None or intact()):
        return StageResult(name, {k: v for k, v in doc.items() if k != "key"}, False, 0.0)
    workdir.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    summary = compute()
    seconds = time.perf_counter() - t0 + float(summary.pop("earlier_seconds", 0.0))
    write_json(marker(workdir, name), {"key": key, **summary, "seconds": round(seconds, 2)})
    return StageResult(name, {**summary, "seconds": round(seconds, 2)}, True, seconds)
