"""``dist-sim``: the Hydra app over ``runner.run``.

    dist-sim scene=pmo out=outputs/sim/pmo shape.category=chair shape.seed=3
    dist-sim scene=sparse_depth out=outputs/sim/sd shape.mesh=bunny.obj
    dist-sim scene=demo out=examples/demo shape.analytic=armchair

A config or shape mistake prints one line naming it and exits with status 2.
"""
from __future__ import annotations

import sys
from contextlib import contextmanager

import hydra
import torch
from omegaconf import DictConfig
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

from .config import CONFIG_DIR, SimConfigError
from .runner import run

console = Console(stderr=True)


class RichReporter:
    def __init__(self, progress: Progress):
        self.progress = progress

    def track(self, items, description, total):
        return self.progress.track(items, total=total, description=description)

    @contextmanager
    def step(self, description):
        task = self.progress.add_task(description, total=None)
        try:
            yield
        finally:
            self.progress.update(task, total=1, completed=1)


def _summary(meta: dict, out: str) -> None:
    effects = ", ".join(f"{k} {v['seconds']:.2f}s" for k, v in meta["effects"].items()) or "none"
    t = meta["timings"]
    console.print(f"[bold]{meta['scene']}[/]: {meta['frames']} frames {meta['width']}x{meta['height']} "
                  f"-> {escape(out)}  (ray casting {t['raycast_fps']:.0f} views/s; total {t['total']:.1f}s)",
                  soft_wrap=True, highlight=False)
    console.print(f"effects: {escape(effects)}", highlight=False, soft_wrap=True)


# An absolute path: a relative one is resolved as a Python package from an installed console
# script, and configs/ is a plain folder.
@hydra.main(version_base=None, config_path=str(CONFIG_DIR), config_name="sim")
def _app(cfg: DictConfig) -> None:
    try:
        columns = (SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TimeElapsedColumn())
        with Progress(*columns, console=console, transient=True, disable=not console.is_terminal) as progress:
            meta = run(cfg, RichReporter(progress))
    except SimConfigError as e:
        console.print(f"dist-sim: error: {escape(str(e))}", style="red", soft_wrap=True, highlight=False)
        sys.exit(2)
    _summary(meta, str(cfg.out))


def main() -> None:
    # The simulator's torch work is small per call (ray generation); intra-op threads only
    # contend with Open3D's pool and with other processes (100x slower on a busy 2-core box).
    torch.set_num_threads(1)
    _app()
