"""DeepSDF's SDF samples for a shape, cached on disk.

Protocol (REFERENCE.md): the shape in the unit sphere (1.03 buffer), ``n`` samples of which
94% are surface points perturbed with Gaussian noise of variance 0.005 and 0.0005 (half
each; std 0.0707 and 0.0224) and 6% uniform in the cube [-1, 1]^3. The file is DeepSDF's:
an npz with ``pos`` (sdf > 0) and ``neg`` (sdf <= 0), rows of (x, y, z, sdf) float32.

Surface points come from the procedural shape's marching-cubes mesh or from the visible
faces of a mesh file; the SDF at the samples is exact for procedural shapes (analytic) and
unsigned distance + winding-number sign for meshes (``shapes.meshes``).

Cache: ``<cache>/<source>/<name>-<key>.npz`` with ``<name>-<key>.json`` beside it (the
normalisation, the settings, counts and seconds). ``key`` hashes the settings and the
shape's identity (the mesh file's bytes, or the procedural field's values at fixed probe
points, so a changed generator never reuses stale samples).

    python -m pipeline.sdf_samples check-signs [--real DIR ...]   # sign agreement table
"""
from __future__ import annotations

import argparse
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


# -- sign agreement ---------------------------------------------------------------------------

def _perturbed(surf: np.ndarray, n: int, seed: int) -> np.ndarray:
    """Surface points [(n + 1) // 2, 3] moved by DeepSDF's two noise scales -> [n, 3]."""
    rng = np.random.default_rng(seed)
    return np.concatenate([surf + rng.normal(scale=sd, size=surf.shape) for sd in NEAR_STD])[:n]


def near_surface_points(verts: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """DeepSDF's near-surface samples [n, 3] of a mesh (both perturbation scales)."""
    return _perturbed(sample_surface(verts, faces, (n + 1) // 2, seed=seed), n, seed)


def holed_agreement(verts: np.ndarray, faces: np.ndarray, drop: float = 0.1, n: int = 20000,
                    seed: int = 0) -> float:
    """Fraction of near-surface samples whose winding-number sign on the closed mesh with a
    random ``drop`` of its faces removed agrees with the exact sign of the closed mesh
    (Open3D's parity sign, exact on a closed mesh)."""
    import open3d as o3d
    import open3d.core as o3c

    from pipeline.shapes.meshes import part_labels
    from pipeline.shapes.winding import inside

    p = near_surface_points(verts, faces, n, seed)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3c.Tensor(verts.astype(np.float32)), o3c.Tensor(faces.astype(np.uint32)))
    truth = scene.compute_signed_distance(o3c.Tensor(p.astype(np.float32))).numpy() < 0
    kept = faces[np.random.default_rng(seed).random(len(faces)) >= drop]
    return float((inside(verts, kept, p, part_labels(kept, len(verts))) == truth).mean())


def near_signs(shape, n: int = 8000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """DeepSDF's near-surface samples [n, 3] of a mesh shape (its visible faces) and their
    winding-number sign [n] (True inside): what the agreement functions compare."""
    from pipeline.shapes.winding import inside

    p = _perturbed(shape.surface_points((n + 1) // 2, seed=seed), n, seed)
    return p, inside(shape.verts, shape.faces, p, shape.labels)


def visibility_agreement(shape, n: int = 8000, seed: int = 0, rays: int = 64,
                         inside_below: float = 0.05, decisive_above: float = 0.25,
                         near: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """Winding-number sign of a mesh shape's near-surface samples against a visibility vote
    (a point is inside when at most ``inside_below`` of ``rays`` random rays escape).

    Returns {"agree": all samples, "agree_decisive": samples where the vote is clear (no ray
    escapes, or at least ``decisive_above`` do), "decisive": their share, "win_inside_vote_outside":
    the share of samples inside by winding number that the vote puts outside (points in a shell
    with an opening, such as a seat open underneath, which some rays leave through)}.
    ``near``: :func:`near_signs` of the same ``shape``, ``n`` and ``seed``, when already computed.
    """
    from pipeline.shapes.winding import visibility_outside

    p, win = near or near_signs(shape, n, seed)
    esc = visibility_outside(shape.verts, shape.faces, p, n_rays=rays, seed=seed + 1)
    dec = (esc == 0) | (esc >= decisive_above)
    vote = esc <= inside_below
    return {"agree": float((vote == win).mean()),
            "agree_decisive": float(((esc[dec] == 0) == win[dec]).mean()), "decisive": float(dec.mean()),
            "win_inside_vote_outside": float((win & ~vote).mean())}


def parity_agreement(shape, n: int = 8000, seed: int = 0, rays: int = 32,
                     near: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """Winding-number sign of a mesh shape's near-surface samples (the same points as
    :func:`visibility_agreement`) against the ray-parity vote (``winding.parity_odd``: inside
    when some body is crossed an odd number of times by more than half of ``rays`` rays).

    Returns {"agree": all samples, "close": the share whose vote is within 0.4-0.6 (a hole
    or a sheet subtending about half of the directions, where either sign is defensible)}.
    ``near`` as in :func:`visibility_agreement`.
    """
    from pipeline.shapes.winding import parity_odd

    p, win = near or near_signs(shape, n, seed)
    odd = parity_odd(shape.verts, shape.faces, p, shape.labels, n_rays=rays, seed=seed + 2).max(1)
    return {"agree": float(((odd > 0.5) == win).mean()), "close": float(((odd >= 0.4) & (odd <= 0.6)).mean())}


def _check_signs(args) -> None:
    """Prints the agreement tables as Markdown (for the README)."""
    from pipeline.shapes import procedural
    from pipeline.shapes.meshes import list_meshes, load_shape

    print("| shape, 10% of faces removed | agreement with the closed mesh's exact sign |")
    print("|---|---|")
    for cat in procedural.CATEGORIES:
        v, f = procedural.make(cat, 0).mesh(128)
        print(f"| {cat}-00000 | {holed_agreement(v, f, n=args.n):.4f} |")
    print()
    print("| real mesh | parity vote | parity vote within 0.4-0.6 | visibility vote | visibility vote, "
          "decisive | decisive share | inside by winding, outside by visibility |")
    print("|---|---|---|---|---|---|---|")
    rows = []
    for folder in args.real:
        for path in list_meshes(folder):
            shape = load_shape(path, "real")
            near = near_signs(shape, args.n)  # the winding numbers, once for both votes
            r = {**{f"p_{k}": v for k, v in parity_agreement(shape, n=args.n, near=near).items()},
                 **visibility_agreement(shape, n=args.n, near=near)}
            rows.append(r)
            print(f"| {Path(folder).name}/{path.stem} | {r['p_agree']:.4f} | {r['p_close']:.4f} | "
                  f"{r['agree']:.4f} | {r['agree_decisive']:.4f} | {r['decisive']:.3f} | "
                  f"{r['win_inside_vote_outside']:.4f} |")
    if rows:
        m = {k: np.mean([r[k] for r in rows]) for k in rows[0]}
        md = {k: np.median([r[k] for r in rows]) for k in ("p_agree", "agree")}
        print(f"| {len(rows)} meshes: mean (median) | {m['p_agree']:.4f} ({md['p_agree']:.4f}) | "
              f"{m['p_close']:.4f} | {m['agree']:.4f} ({md['agree']:.4f}) | {m['agree_decisive']:.4f} | "
              f"{m['decisive']:.3f} | {m['win_inside_vote_outside']:.4f} |")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m pipeline.sdf_samples")
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("check-signs", help="measure sign agreement (closed-with-holes and real meshes)")
    c.add_argument("--real", nargs="*", default=["../shared/data/shapes/chairs", "../shared/data/shapes/tables"])
    c.add_argument("--n", type=int, default=8000, help="near-surface samples per shape")
    args = ap.parse_args(argv)
    if args.cmd == "check-signs":
        _check_signs(args)


if __name__ == "__main__":
    main()
