"""Mesh files as shape sources: any folder of .obj / .ply / .off (/.stl) meshes.

A mesh is loaded with trimesh (scenes merged into one mesh), its duplicate vertices merged
and its faces wound consistently within each connected part, rotated about y into the
category's front convention when its source says so, and normalised as DeepSDF does:
bbox centre to the origin, max distance from it 1 / 1.03. The normalisation (centre, scale,
rotation) is kept so samples and meshes can be mapped back to the file's frame:
``x_canonical = scale * R_y (x_file - centre)``.

Signed distance: the unsigned distance to the triangles (Open3D, exact) with the sign of
the generalized winding number per connected part (``winding.inside``), because real CAD
meshes are open and Open3D's own sign (ray parity) is wrong inside open parts.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .primitives import BUFFER, rotation
from .winding import inside, visibility_outside

MESH_SUFFIXES = (".obj", ".ply", ".off", ".stl")


class MeshError(ValueError):
    """A mesh file that cannot be used; the message names the file."""


def list_meshes(folder: str | Path) -> list[Path]:
    """Mesh files directly in ``folder``, sorted by name."""
    d = Path(folder)
    if not d.is_dir():
        raise MeshError(f"mesh folder not found: {d}")
    return sorted(p for p in d.iterdir() if p.suffix.lower() in MESH_SUFFIXES)


def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(verts [V, 3] float64, faces [F, 3] int64) in the file's frame, vertices merged,
    degenerate and repeated faces dropped, winding made consistent within each connected
    part. Repeated faces matter: double-sided CAD exports hold every triangle twice with
    opposite orientations, whose solid angles cancel to a winding number of 0."""
    import trimesh

    try:
        m = trimesh.load(Path(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many kinds for unreadable files
        raise MeshError(f"cannot read {path}: {str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise MeshError(f"{path}: no triangles")
    m.merge_vertices()
    m.update_faces(m.nondegenerate_faces())
    _, first = np.unique(np.sort(m.faces, axis=1), axis=0, return_index=True)
    m.update_faces(np.sort(first))
    m.remove_unreferenced_vertices()
    trimesh.repair.fix_winding(m)
    v, f = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
    return v, orient_outward(v, f, m.face_adjacency)


def orient_outward(verts: np.ndarray, faces: np.ndarray, adjacency: np.ndarray,
                   probes: int = 48, seed: int = 0) -> np.ndarray:
    """Faces [F, 3] with each manifold patch (faces joined across edges used exactly twice,
    ``adjacency`` [E, 2] face pairs, already wound consistently) turned to face outwards.

    Outwards is the side from which more random rays escape the mesh, probed just off
    ``probes`` points of the patch. Parts glued along non-manifold edges (a seat modelled
    as a top and a bottom sheet sharing a rim) come out of ``fix_winding`` with opposite
    orientations, and their solid angles would cancel; patches seen from neither side
    (buried faces) are left as they are.
    """
    import trimesh

    f = faces.copy()
    patches = trimesh.graph.connected_components(adjacency, nodes=np.arange(len(f)), min_len=1)
    tri = verts[f]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(normal, axis=1)
    unit = normal / np.maximum(area, 1e-30)[:, None]
    rng = np.random.default_rng(seed)
    pts, owner, sides = [], [], []
    for k, idx in enumerate(patches):
        pick = rng.choice(idx, size=probes, p=area[idx] / area[idx].sum()) if area[idx].sum() > 0 else idx[:1]
        w = rng.dirichlet(np.ones(3), size=len(pick))
        p = (w[:, :, None] * tri[pick]).sum(1)
        eps = 1e-4 * unit[pick]
        pts += [p + eps, p - eps]
        owner += [np.full(len(pick), k)] * 2
        sides += [np.ones(len(pick)), -np.ones(len(pick))]
    escape = visibility_outside(verts, f, np.concatenate(pts), n_rays=16, seed=seed)
    score = np.bincount(np.concatenate(owner), weights=escape * np.concatenate(sides),
                        minlength=len(patches))
    for k in np.flatnonzero(score < 0):
        f[patches[k]] = f[patches[k]][:, ::-1]
    return f


def part_labels(faces: np.ndarray, n_verts: int) -> np.ndarray:
    """Connected part of each face [F] (faces sharing a vertex are connected)."""
    from scipy.sparse import bmat, coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces)
    rows = np.repeat(np.arange(len(f)), 3)
    g = coo_matrix((np.ones(len(rows)), (rows, f.reshape(-1))), shape=(len(f), n_verts))
    # Faces and vertices as one bipartite graph: its components give the face parts.
    adj = bmat([[None, g], [g.T, None]])
    _, lab = connected_components(adj, directed=False)
    _, lab_f = np.unique(lab[: len(f)], return_inverse=True)
    return lab_f


def normalisation(verts: np.ndarray) -> tuple[np.ndarray, float]:
    """DeepSDF's: (bbox centre [3], scale) with max |scale * (v - centre)| = 1 / 1.03."""
    centre = (verts.min(0) + verts.max(0)) / 2
    return centre, float(1.0 / (BUFFER * np.linalg.norm(verts - centre, axis=1).max()))


@dataclass
class MeshShape:
    """A mesh in the canonical frame: ``verts`` [V, 3], ``faces`` [F, 3], ``labels`` [F]
    (connected parts), ``normalisation`` {centre, scale, rotate_y_deg} from the file frame."""

    name: str
    category: str
    path: str
    verts: np.ndarray
    faces: np.ndarray
    labels: np.ndarray
    normalisation: dict = field(default_factory=dict)

    def mesh(self, resolution: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The canonical mesh itself (``resolution`` is for procedural shapes)."""
        return self.verts, self.faces

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance [P] at canonical points [P, 3]: exact unsigned distance, sign of
        the per-part winding number."""
        import open3d as o3d
        import open3d.core as o3c

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3c.Tensor(self.verts.astype(np.float32)),
                            o3c.Tensor(self.faces.astype(np.uint32)))
        d = scene.compute_distance(o3c.Tensor(np.asarray(points, np.float32))).numpy()
        ins = inside(self.verts, self.faces, points, self.labels)
        return np.where(ins, -d, d).astype(np.float32)

    def surface_points(self, n: int, seed: int = 0, resolution: int | None = None) -> np.ndarray:
        """``n`` area-weighted points [n, 3] on faces visible from outside: like DeepSDF's
        rendered views, faces buried inside other parts (a leg's cap inside a seat) give
        no surface samples."""
        rng = np.random.default_rng(seed)
        tri = self.verts[self.faces]
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area = np.linalg.norm(normal, axis=1)
        normal = normal / np.maximum(area, 1e-30)[:, None]
        cdf = np.cumsum(area)
        got: list[np.ndarray] = []
        while sum(len(g) for g in got) < n:
            m = 2 * n
            t = np.minimum(np.searchsorted(cdf, rng.random(m) * cdf[-1], side="right"), len(tri) - 1)
            r1, r2 = np.sqrt(rng.random(m)), rng.random(m)
            w = np.stack([1 - r1, r1 * (1 - r2), r1 * r2], 1)
            p = (w[:, :, None] * tri[t]).sum(1)
            eps = 1e-4 * normal[t]
            seen = (visibility_outside(self.verts, self.faces, np.concatenate([p + eps, p - eps]),
                                       n_rays=16, seed=int(rng.integers(1 << 31))) > 0)
            got.append(p[seen[:m] | seen[m:]])
        return np.concatenate(got)[:n]


def load_shape(path: str | Path, category: str, rotate_y_deg: float = 0.0,
               long_axis_x: bool = False) -> MeshShape:
    """A mesh file as a canonical :class:`MeshShape` named ``<folder>/<stem>``.

    ``rotate_y_deg`` turns the source's front to +z; ``long_axis_x`` then turns a further
    90 degrees when the z extent exceeds the x extent (tables have no front; their long
    side goes along x, as in the procedural tables).
    """
    p = Path(path)
    v, f = load_mesh(p)
    R = rotation("y", rotate_y_deg)
    v_rot = v @ R.T
    ext = v_rot.max(0) - v_rot.min(0)
    if long_axis_x and ext[2] > ext[0]:
        rotate_y_deg += 90.0
        R = rotation("y", rotate_y_deg)
        v_rot = v @ R.T
    centre, scale = normalisation(v_rot)
    return MeshShape(
        name=f"{p.parent.name}/{p.stem}", category=category, path=str(p),
        verts=scale * (v_rot - centre), faces=f, labels=part_labels(f, len(v)),
        normalisation={"centre_rotated": centre.tolist(), "scale": scale,
                       "rotate_y_deg": float(rotate_y_deg)},
    )


def augmented(shape: MeshShape, mirror: bool = False,
              stretch: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> MeshShape:
    """A copy of a canonical mesh, mirrored about x = 0 and / or scaled per axis, then
    normalised again; named ``<folder>/<stem>~mirror`` or ``~s<sx>x<sy>x<sz>``.

    The copy is a new mesh, not new samples of the old one: its signed distances are computed
    again (a stretched SDF is not the SDF of the stretched shape). Mirroring reverses the faces
    so that they still face outwards."""
    if mirror and tuple(stretch) != (1.0, 1.0, 1.0):
        raise ValueError("augmented: one change a copy (mirror or stretch)")
    factors = np.array([-1.0, 1.0, 1.0]) if mirror else np.asarray(stretch, np.float64)
    v = shape.verts * factors
    faces = shape.faces[:, ::-1].copy() if np.prod(factors) < 0 else shape.faces
    centre, scale = normalisation(v)
    tag = "mirror" if mirror else "s" + "x".join(f"{f:g}" for f in stretch)
    return MeshShape(
        name=f"{shape.name}~{tag}", category=shape.category, path=shape.path,
        verts=scale * (v - centre), faces=faces, labels=shape.labels,
        normalisation={**shape.normalisation, "augment": tag, "augment_centre": centre.tolist(),
                       "augment_scale": scale})
