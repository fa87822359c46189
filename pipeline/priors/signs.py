"""Is the sign of a mesh's SDF samples right? Winding numbers against independent votes.

Real CAD meshes are open, overlap and interpenetrate, so no sign method is exact on them; the
winding-number sign the samples use (``shapes.winding``) is checked against a visibility vote
(inside when almost no random ray escapes) and a ray-parity vote (Nooruddin and Turk 2003),
and against the exact sign on closed meshes with faces removed:

    python -m pipeline.priors.signs check-signs [--real DIR ...] [--n 8000]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from .config import mesh_folder
from .samples import perturbed, near_surface_points


def holed_agreement(verts: np.ndarray, faces: np.ndarray, drop: float = 0.1, n: int = 20000,
                    seed: int = 0) -> float:
    """Fraction of near-surface samples whose winding-number sign on the closed mesh with a
    random ``drop`` of its faces removed agrees with the exact sign of the closed mesh
    (Open3D's parity sign, exact on a closed mesh)."""
    import open3d as o3d
    import open3d.core as o3c

    from .shapes.meshes import part_labels
    from .shapes.winding import inside

    p = near_surface_points(verts, faces, n, seed)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3c.Tensor(verts.astype(np.float32)), o3c.Tensor(faces.astype(np.uint32)))
    truth = scene.compute_signed_distance(o3c.Tensor(p.astype(np.float32))).numpy() < 0
    kept = faces[np.random.default_rng(seed).random(len(faces)) >= drop]
    return float((inside(verts, kept, p, part_labels(kept, len(verts))) == truth).mean())


def near_signs(shape, n: int = 8000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """DeepSDF's near-surface samples [n, 3] of a mesh shape (its visible faces) and their
    winding-number sign [n] (True inside): what the agreement functions compare."""
    from .shapes.winding import inside

    p = perturbed(shape.surface_points((n + 1) // 2, seed=seed), n, seed)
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
    from .shapes.winding import visibility_outside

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
    from .shapes.winding import parity_odd

    p, win = near or near_signs(shape, n, seed)
    odd = parity_odd(shape.verts, shape.faces, p, shape.labels, n_rays=rays, seed=seed + 2).max(1)
    return {"agree": float(((odd > 0.5) == win).mean()), "close": float(((odd >= 0.4) & (odd <= 0.6)).mean())}


def _check_signs(args) -> None:
    """Prints the agreement tables as Markdown (for the README)."""
    from .shapes import procedural
    from .shapes.meshes import list_meshes, load_shape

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
        for path in list_meshes(mesh_folder(folder)):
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
    ap = argparse.ArgumentParser(prog="python -m pipeline.priors.signs")
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("check-signs", help="measure sign agreement (closed-with-holes and real meshes)")
    c.add_argument("--real", nargs="*", default=["../shared/data/shapes/chairs", "../shared/data/shapes/tables"],
                   help="mesh folders (relative: from the repository root)")
    c.add_argument("--n", type=int, default=8000, help="near-surface samples per shape")
    args = ap.parse_args(argv)
    if args.cmd == "check-signs":
        _check_signs(args)


if __name__ == "__main__":
    main()
