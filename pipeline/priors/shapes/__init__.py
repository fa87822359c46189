"""Shape sources for the priors: procedural categories (exact SDFs) and mesh folders.

Both kinds give ``name``, ``category``, ``normalisation``, ``mesh(resolution)``,
``surface_points(n, seed, resolution)`` and ``sdf(points [P, 3]) -> [P]`` in the canonical
frame (docs/conventions.md); ``priors.samples`` and ``priors.train`` use only these.
"""
from .meshes import MeshShape, list_meshes, load_shape
from .procedural import CATEGORIES, VARIANTS, Shape, make

__all__ = ["CATEGORIES", "VARIANTS", "MeshShape", "Shape", "list_meshes", "load_shape", "make"]
