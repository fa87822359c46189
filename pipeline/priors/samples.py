"""DeepSDF's SDF samples for a shape, cached on disk.

Protocol (DeepSDF's): the shape in the unit sphere (1.03 buffer), ``n`` samples of which
94% are surface points perturbed with Gaussian noise of variance 0.005 and 0.0005 (half
each; std 0.0707 and 0.0224) and 6% uniform in the cube [-1, 1]^3. The file is DeepSDF's:
an npz with ``pos`` (sdf > 0) and ``neg`` (sdf <= 0), rows of (x, y, z, sdf) float32.

Surface points come from the procedural shape's marching-cubes mesh or from the visible
faces of a mesh file; the SDF at the samples is exact for procedural shapes (analytic) and
unsigned distance + winding-number sign for meshes (``shapes.meshes``; ``signs`` checks that
sign against two independent votes).

Cache: ``<cache>/<source>/<name>-<key>.npz`` with ``<name>-<key>.json`` beside it (the
normalisation, the settings, counts and seconds). ``key`` hashes the settings and the
shape's identity (the mesh file's bytes, or the procedural field's values at fixed probe
points, so a changed generator never reuses stale samples).
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from dist_core.meshing import sample_surface

NEAR_STD = (0.005 ** 0.5, 0.0005 ** 0.5)


@dataclass(frozen=True)
class SamplingConfig:
    n: int = 500_000  # samples per shape (DeepSDF); CPU training uses fewer
    uniform_frac: float = 0.06  # uniform in the cube; the rest near the surface
    seed: int = 0
    surface_resolution: int = 128  # marching-cubes grid of procedural surfaces


def _shape_identity(shape) -> str:
    if hasattr(shape, "path"):
        h = hashlib.sha1(Path(shape.path).read_bytes())
        h.update(json.dumps(shape.normalisation, sort_keys=True).encode())
        return h.hexdigest()
    probe = np.random.default_rng(12345).uniform(-1, 1, (512, 3))
    return hashlib.sha1(np.round(shape.sdf(probe), 5).tobytes()).hexdigest()


def cache_key(shape, cfg: SamplingConfig) -> str:
    h = hashlib.sha1(json.dumps(asdict(cfg), sort_keys=True).encode())
    h.update(_shape_identity(shape).encode())
    return h.hexdigest()[:12]


def sample(shape, cfg: SamplingConfig) -> tuple[np.ndarray, np.ndarray]:
    """(pos [P, 4], neg [N, 4]) float32 rows (x, y, z, sdf), P + N = cfg.n, canonical frame."""
    rng = np.random.default_rng(cfg.seed)
    n_uni = int(round(cfg.n * cfg.uniform_frac))
    n_surf = (cfg.n - n_uni + 1) // 2
    surf = shape.surface_points(n_surf, seed=cfg.seed, resolution=cfg.surface_resolution)
    near = np.concatenate([surf + rng.normal(scale=s, size=surf.shape) for s in NEAR_STD])
    pts = np.concatenate([near[: cfg.n - n_uni], rng.uniform(-1, 1, (n_uni, 3))])
    sdf = shape.sdf(pts)
    rows = np.concatenate([pts, sdf[:, None]], 1).astype(np.float32)
    return rows[sdf > 0], rows[sdf <= 0]


def cached(shape, cfg: SamplingConfig, cache_dir: str | Path) -> Path:
    """The sample file of ``shape`` (computed and written on first use)."""
    source, _, stem = shape.name.rpartition("/")
    d = Path(cache_dir) / (source or shape.category)
    path = d / f"{stem}-{cache_key(shape, cfg)}.npz"
    if path.exists():
        return path
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    pos, neg = sample(shape, cfg)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, pos=pos, neg=neg)
    tmp.rename(path)  # a killed run leaves no half-written cache entry
    meta = {"name": shape.name, "category": shape.category, "normalisation": shape.normalisation,
            "sampling": asdict(cfg), "pos": len(pos), "neg": len(neg),
            "seconds": round(time.perf_counter() - t0, 3)}
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2))
    return path


def load(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(pos [P, 4], neg [N, 4]) from a DeepSDF sample file."""
    with np.load(path) as z:
        return z["pos"], z["neg"]


def perturbed(surf: np.ndarray, n: int, seed: int) -> np.ndarray:
    """Surface points [(n + 1) // 2, 3] moved by DeepSDF's two noise scales -> [n, 3]."""
    rng = np.random.default_rng(seed)
    return np.concatenate([surf + rng.normal(scale=sd, size=surf.shape) for sd in NEAR_STD])[:n]


def near_surface_points(verts: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """DeepSDF's near-surface samples [n, 3] of a mesh (both perturbation scales)."""
    return perturbed(sample_surface(verts, faces, (n + 1) // 2, seed=seed), n, seed)
