"""A run's picture: its overlays beside its mesh, by one command (the README's demo picture):

    python -m pipeline.experiments.overview WORKDIR OUT.png [--frames 3] [--height 240]
"""
from __future__ import annotations

import argparse
from pathlib import Path

from ..pictures import overview


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m pipeline.experiments.overview", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workdir", help="a dist-recon work dir (with overlays/ and mesh_canonical.ply)")
    ap.add_argument("out", help="the picture to write (.png)")
    ap.add_argument("--frames", type=int, default=3, help="overlays shown, spread over them (default 3)")
    ap.add_argument("--height", type=int, default=240, help="the row's height in pixels (default 240)")
    a = ap.parse_args(argv)
    try:
        overview(Path(a.workdir), Path(a.out), frames=a.frames, height=a.height)
    except FileNotFoundError as e:
        raise SystemExit(f"overview: {e}") from None


if __name__ == "__main__":
    main()
