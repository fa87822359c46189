"""Shapes for the simulator, always returned in the canonical (prior) frame (docs/conventions.md).

Sources, in order of precedence: a mesh file (``shape.mesh``), a fixed analytic shape
(``shape.analytic``, e.g. the armchair of the shipped demo), or a procedural category and
seed (``shape.category``, ``shape.seed``).

Procedural shapes are the priors' own generators (``pipeline.shapes.procedural``): held-out
seeds (configs/prior/<category>.yaml, test_seeds) give scenes of shapes a prior never saw.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

import dist_core as dc
from dist_core import analytic

from ..priors.shapes import procedural
from .config import ShapeConfig
from .errors import SimConfigError


class ShapeError(SimConfigError):
    """A shape that cannot be loaded or built; the message names the file or the shape."""


def canonical(verts: np.ndarray) -> np.ndarray:
    """DeepSDF normalisation: bounding-box centre to the origin, max distance 1 / 1.03."""
    centre = (verts.min(0) + verts.max(0)) / 2
    v = verts - centre
    return v / (1.03 * np.linalg.norm(v, axis=1).max())


def load_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise ShapeError(f"shape.mesh: no such file: {p}")
    try:
        mesh = trimesh.load(p, force="mesh", process=False)
    except Exception as e:  # trimesh raises many kinds for unreadable files
        reason = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ShapeError(f"shape.mesh: cannot read {p}: {reason}") from None
    faces = np.asarray(getattr(mesh, "faces", np.zeros((0, 3))), dtype=np.int64)
    if len(faces) == 0:
        raise ShapeError(f"shape.mesh: {p} has no triangles")
    return np.asarray(mesh.vertices, dtype=np.float64), faces


# Fixed shapes: name -> (category, field). The demo's armchair is not among the chairs the
# procedural priors train on.
ANALYTIC: dict[str, tuple[str, Callable[[], analytic.Union]]] = {
    "armchair": ("chair", lambda: analytic.chair(arms=True)),
}


def _mesh_field(field, resolution: int) -> tuple[np.ndarray, np.ndarray]:
    verts, faces = dc.marching_cubes(field, resolution=resolution)
    return canonical(verts), faces


def shape_mesh(cfg: ShapeConfig) -> tuple[np.ndarray, np.ndarray, str | None, int | None]:
    """The scene's shape: ``(verts [V, 3] canonical, faces [F, 3], category, seed)``.

    A mesh file has no category or seed of its own (None); the caller may still record
    ``shape.category`` for it.
    """
    if cfg.mesh:
        verts, faces = load_mesh(cfg.mesh)
        return canonical(verts), faces, None, None
    if cfg.analytic:
        if cfg.analytic not in ANALYTIC:
            raise ShapeError(f"shape.analytic: unknown shape {cfg.analytic!r} (known: {sorted(ANALYTIC)})")
        category, make = ANALYTIC[cfg.analytic]
        return (*_mesh_field(make(), cfg.resolution), category, None)
    if cfg.category not in procedural.CATEGORIES:
        raise ShapeError(f"shape.category: no procedural source for {cfg.category!r} (known: {list(procedural.CATEGORIES)})")
    verts, faces = procedural.make(cfg.category, int(cfg.seed)).mesh(cfg.resolution)
    return canonical(verts), faces, cfg.category, cfg.seed
