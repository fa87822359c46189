"""Shapes for the simulator, always returned in the canonical (prior) frame of DESIGN.md.

Sources, in order of precedence: a mesh file (``shape.mesh``), a fixed analytic shape
(``shape.analytic``, e.g. the armchair of the shipped demo), or a procedural category and
seed (``shape.category``, ``shape.seed``).

INTERIM: the procedural categories here are seeded unions of boxes from
``dist_core.analytic`` meshed with marching cubes, a stand-in until the priors issue ships
its procedural categories in their own module. ``shape_mesh`` is the one hook to switch.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

import dist_core as dc
from dist_core import analytic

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


def _uniform(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def interim_chair(rng: np.random.Generator) -> analytic.Union:
    """INTERIM procedural chair: dist_core's chair with seeded proportions and arms."""
    return analytic.chair(
        arms=bool(rng.random() < 0.4),
        half_width=_uniform(rng, 0.22, 0.34),
        half_depth=_uniform(rng, 0.22, 0.32),
        seat_thickness=_uniform(rng, 0.04, 0.09),
        leg_length=_uniform(rng, 0.40, 0.62),
        leg_width=_uniform(rng, 0.045, 0.08),
        back_height=_uniform(rng, 0.30, 0.65),
        back_thickness=_uniform(rng, 0.04, 0.08),
        arm_height=_uniform(rng, 0.16, 0.26),
    )


def interim_table(rng: np.random.Generator) -> analytic.Union:
    """INTERIM procedural table: a top on four legs, with a seeded lower shelf."""
    hw, hd = _uniform(rng, 0.35, 0.6), _uniform(rng, 0.25, 0.45)
    top_t, leg_len, lw = _uniform(rng, 0.04, 0.08), _uniform(rng, 0.45, 0.7), _uniform(rng, 0.04, 0.08)
    inset = _uniform(rng, 0.0, 0.06)
    parts = [analytic.Box((hw, top_t / 2, hd), (0.0, -top_t / 2, 0.0))]
    # Legs reach half-way into the top: coincident faces would leave f = 0 on inner planes.
    leg_half = (leg_len + top_t / 2) / 2
    lx, lz = hw - lw / 2 - inset, hd - lw / 2 - inset
    for x in (-lx, lx):
        for z in (-lz, lz):
            parts.append(analytic.Box((lw / 2, leg_half, lw / 2), (x, -top_t / 2 - leg_half, z)))
    if rng.random() < 0.5:
        shelf_y = -top_t - _uniform(rng, 0.55, 0.8) * leg_len
        parts.append(analytic.Box((lx, 0.015, lz), (0.0, shelf_y, 0.0)))  # ends inside the legs
    return analytic.Union(*parts)


INTERIM: dict[str, Callable[[np.random.Generator], analytic.Union]] = {
    "chair": interim_chair,
    "table": interim_table,
}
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
    if cfg.category not in INTERIM:
        raise ShapeError(f"shape.category: no procedural source for {cfg.category!r} (known: {sorted(INTERIM)})")
    rng = np.random.default_rng(cfg.seed)
    return (*_mesh_field(INTERIM[cfg.category](rng), cfg.resolution), cfg.category, cfg.seed)
