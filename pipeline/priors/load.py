"""Shape priors by name (``models/<name>``) or by path, in DeepSDF's experiment layout."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

import dist_core as dc

from .. import REPO_ROOT
from ..errors import InputError

MODELS = REPO_ROOT / "models"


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


def load_prior(ref: str, device: torch.device | str = "cpu") -> dc.Decoder:
    """The fixed prior ``ref`` (a name or a folder) on ``device``: only codes and poses are
    fitted to it."""
    path = prior_path(ref)
    try:
        dec = dc.Decoder.load(path, map_location=torch.device(device))
    except Exception as e:  # torch and json raise many kinds for a damaged or foreign checkpoint
        first = (str(e).splitlines() or [type(e).__name__])[0][:160]
        raise InputError(path, f"not a readable prior in DeepSDF's layout ({type(e).__name__}: {first})") from None
    dec.eval()
    for p in dec.parameters():
        p.requires_grad_(False)
    return dec


def decoder_mesh(dec: dc.Decoder, code: torch.Tensor, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of the decoder at ``code`` [L] over [-1, 1]^3 (bf16 where fast)."""
    device = next(dec.parameters()).device
    dtype = torch.bfloat16 if dc.bf16_supported(device) else torch.float32
    field = dec.bind(code.detach().to(device)).for_marching(dtype)
    # A trained decoder is only roughly 1-Lipschitz near its surface (a looser bound keeps thin
    # parts) and no distance at all beyond its training clamp (every shipped prior's
    # ClampingDistance is DeepSDF's 0.1): without the cap the chair prior's sparse mesh lost
    # faces against the dense one (docs/performance.md).
    return dc.marching_cubes(field, resolution=resolution, lipschitz=2.0, trust=0.1)
