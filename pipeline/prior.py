"""Shape priors by name (``models/<name>``) or by path, in DeepSDF's experiment layout."""
from __future__ import annotations

from pathlib import Path

import dist_core as dc

from .stage import InputError

MODELS = Path(__file__).resolve().parent.parent / "models"


def known_priors() -> list[str]:
    return sorted(p.name for p in MODELS.iterdir() if (p / "specs.json").exists()) if MODELS.is_dir() else []


def prior_path(name: str) -> Path:
    p = Path(str(name))
    if (p / "specs.json").exists():
        return p
    if (MODELS / str(name) / "specs.json").exists():
        return MODELS / str(name)
    known = ", ".join(known_priors()) or "none shipped yet"
    raise InputError(name, f"unknown prior (not a folder with specs.json, nor one of: {known})")


def prior_ref(cfg) -> str:
    """The prior a reconstruction config names: ``prior_dir`` if set, else ``prior.name``."""
    return str(cfg.prior_dir) if cfg.get("prior_dir") else str(cfg.prior.name)


def load_prior(cfg) -> dc.Decoder:
    dec = dc.Decoder.load(prior_path(prior_ref(cfg)))
    dec.eval()
    for p in dec.parameters():
        p.requires_grad_(False)  # the prior is fixed: only the code and the pose are fitted
    return dec
