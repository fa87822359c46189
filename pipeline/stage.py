"""What every reconstruction stage shares: its work dir, its settings hash, and bad input.

A stage is ``run(cfg, workdir) -> dict`` in its own module. It reads the files the stages
before it wrote and writes its own, then records ``<stage>.done.json`` holding the hash of
the settings it ran with; a rerun with the same settings skips it (hloc style).
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

# The stages in the order they run (``evaluate`` follows them and reads their summaries).
STAGES = ("ingest", "poses", "observe", "align", "optimize", "export")


class InputError(Exception):
    """Bad user input: the CLI prints the one-line message and exits with code 2."""

    def __init__(self, path, problem: str):
        super().__init__(f"{path}: {problem}")


def settings_hash(*parts: Any) -> str:
    """Stable hash of config sections (DictConfig, dicts, strings)."""
    norm = [OmegaConf.to_container(p, resolve=True) if isinstance(p, DictConfig) else p for p in parts]
    return hashlib.sha1(json.dumps(norm, sort_keys=True, default=str).encode()).hexdigest()[:16]


def is_done(workdir: Path, stage: str, key: str) -> dict | None:
    f = Path(workdir) / f"{stage}.done.json"
    if f.exists():
        doc = json.loads(f.read_text())
        if doc.get("key") == key:
            return doc
    return None


def mark_done(workdir: Path, stage: str, key: str, summary: dict) -> dict:
    doc = {"key": key, **summary}
    (Path(workdir) / f"{stage}.done.json").write_text(json.dumps(doc, indent=1) + "\n")
    return doc


def read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(path, "missing") from None
    except json.JSONDecodeError as e:
        raise InputError(path, f"malformed JSON ({e.msg} at line {e.lineno})") from None


def write_json(path: Path, doc: dict) -> None:
    Path(path).write_text(json.dumps(doc, indent=1) + "\n")


@contextmanager
def native_output_to(path: Path):
    """Send what C libraries print (FFmpeg, glog) to ``path`` instead of the terminal.

    Python-level streams are flushed first and left alone; only file descriptors 1 and 2 are
    redirected, since native code writes to them directly.
    """
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    with open(path, "ab") as log:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
