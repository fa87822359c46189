"""``dist-sim``: the Hydra app over ``runner.run``.

    dist-sim scene=pmo out=outputs/sim/pmo shape.category=chair shape.seed=3
    dist-sim scene=sparse_depth out=outputs/sim/sd shape.mesh=bunny.obj
    dist-sim scene=demo out=examples/demo shape.analytic=armchair

A config or shape mistake prints one line naming it and exits with status 2.
"""
from __future__ import annotations

import sys

import hydra
import torch
from omegaconf import DictConfig

from ..console import Bars, error, say
from .. import CONFIG_DIR
from .config import SimConfigError
from .runner import run


def _summary(meta: dict, out: str) -> None:
    effects = ", ".join(f"{k} {v['seconds']:.2f}s" for k, v in meta["effects"].items()) or "none"
    t = meta["timings"]
    say(f"{meta['scene']}: {meta['frames']} frames {meta['width']}x{meta['height']} -> {out}  "
        f"(ray casting {t['raycast_fps']:.0f} views/s; total {t['total']:.1f}s)")
    say(f"effects: {effects}")


# An absolute path: a relative one is resolved as a Python package from an installed console
# script, and configs/ is a plain folder.
@hydra.main(version_base=None, config_path=str(CONFIG_DIR), config_name="sim")
def _app(cfg: DictConfig) -> None:
    try:
        with Bars() as bars:  # the runner's Reporter: track() and step()
            meta = run(cfg, bars)
    except SimConfigError as e:
        error("dist-sim", str(e))
        sys.exit(2)
    _summary(meta, str(cfg.out))


def main() -> None:
    # The simulator's torch work is small per call (ray generation); intra-op threads only
    # contend with Open3D's pool and with other processes (100x slower on a busy 2-core box).
    torch.set_num_threads(1)
    _app()
