"""Inside/outside for open meshes: generalized winding numbers (Jacobson et al. 2013) and two
independent references, a visibility vote and a ray-parity vote.

The winding number of a point q is the signed solid angle the surface subtends at q over
4 pi: 1 inside a closed, outward-oriented surface, 0 outside, and on an open surface it
degrades gracefully (a hole of solid angle h lowers an interior point's value by h / 4 pi)
instead of flipping, which is why it replaces ray parity (Open3D's sign) here.

Speed: exact solid angles cost one triangle per point and triangle. Triangles are grouped
into spatial clusters of ``leaf`` triangles and points into cells; a cluster far from a cell
(distance > ``beta`` times the cluster radius, from every point of the cell) contributes its
dipole term ``N . (c - q) / |c - q|^3`` (N the summed area vector, c its centroid), the
Barnes-Hut form of Barill et al. 2018 at first order; near clusters are summed exactly.

Real CAD meshes are collections of separately modelled parts ("bodies": connected
components), some with inverted orientation. With ``labels`` the winding number is kept per
body, and a point is inside when any body encloses it with ``|w| > 0.5``: an inverted part
still counts, and overlapping parts do not add up to 2.
"""
from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["winding_numbers", "inside", "visibility_outside", "parity_odd"]


def _split(points: np.ndarray, idx: np.ndarray, leaf: int) -> list[np.ndarray]:
    """Median splits along the longest bbox axis until every group has <= leaf items."""
    out, todo = [], [idx]
    while todo:
        i = todo.pop()
        if len(i) <= leaf:
            out.append(i)
            continue
        p = points[i]
        axis = int(np.argmax(p.max(0) - p.min(0)))
        order = np.argsort(p[:, axis], kind="stable")
        half = len(i) // 2
        todo += [i[order[:half]], i[order[half:]]]
    return out


def _solid_angles(tri: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Signed solid angles of triangles tri [T, 3, 3] at points q [Q, 3] -> [Q, T]
    (Van Oosterom and Strackee 1983; positive seen from behind an outward face)."""
    a = tri[None, :, 0] - q[:, None]
    b = tri[None, :, 1] - q[:, None]
    c = tri[None, :, 2] - q[:, None]
    la, lb, lc = a.norm(dim=-1), b.norm(dim=-1), c.norm(dim=-1)
    det = (a * torch.cross(b, c, dim=-1)).sum(-1)
    den = la * lb * lc + (a * b).sum(-1) * lc + (b * c).sum(-1) * la + (c * a).sum(-1) * lb
    return 2.0 * torch.atan2(det, den)


def winding_numbers(verts: np.ndarray, faces: np.ndarray, points: np.ndarray,
                    labels: np.ndarray | None = None, leaf: int = 16, cell: int = 32,
                    beta: float = 3.0, block: int = 1 << 21, dtype=np.float32) -> np.ndarray:
    """Winding numbers [P, B] of points [P, 3] w.r.t. the mesh (verts [V, 3], faces [F, 3]),
    one column per body (``labels`` [F] in 0..B-1; one body when None).

    Defaults (float32, clusters of 16 triangles, cells of 32 points, beta 3) were tuned on a
    35k-face mesh: 20k near-surface points in ~3 s on one core, within 0.003 of the exact
    float64 sum. ``block`` bounds the [points x triangles] work arrays of the exact part.
    """
    v = np.asarray(verts, dtype)
    f = np.asarray(faces, np.int64)
    pts = np.asarray(points, dtype)
    labels = np.zeros(len(f), np.int64) if labels is None else np.asarray(labels, np.int64)
    n_body = int(labels.max()) + 1 if len(labels) else 1
    tri = v[f]  # [F, 3, 3]
    centroid = tri.mean(1)
    area_vec = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # [F, 3]
    clusters = []
    for b in range(n_body):
        clusters += _split(centroid, np.flatnonzero(labels == b), leaf)
    cc, cr, cn, cb = [], [], [], []
    for i in clusters:
        w = np.linalg.norm(area_vec[i], axis=1) + 1e-30
        c = (centroid[i] * w[:, None]).sum(0) / w.sum()
        cc.append(c)
        cr.append(np.linalg.norm(tri[i].reshape(-1, 3) - c, axis=1).max())
        cn.append(area_vec[i].sum(0))
        cb.append(labels[i[0]])
    cc, cr = np.array(cc), np.array(cr)
    t_cc, t_cn = torch.from_numpy(cc.astype(dtype)), torch.from_numpy(np.array(cn, dtype))
    t_cb = torch.from_numpy(np.array(cb, np.int64))
    t_tri = torch.from_numpy(tri)
    t_lab = torch.from_numpy(labels)
    out = torch.zeros(len(pts), n_body, dtype=t_tri.dtype)
    t_pts = torch.from_numpy(pts)
    for ci in _split(pts, np.arange(len(pts)), cell):
        p = pts[ci]
        centre = (p.min(0) + p.max(0)) / 2
        radius = np.linalg.norm(p - centre, axis=1).max()
        far = np.linalg.norm(cc - centre, axis=1) - radius > beta * cr
        q = t_pts[ci]
        acc = torch.zeros(len(ci), n_body, dtype=t_tri.dtype)
        if far.any():
            fi = torch.from_numpy(np.flatnonzero(far))
            d = t_cc[fi][None] - q[:, None]  # [Q, C, 3]
            dip = (d * t_cn[fi][None]).sum(-1) / d.norm(dim=-1).pow(3)
            acc.index_add_(1, t_cb[fi], dip)
        near = np.flatnonzero(~far)
        if len(near):
            ti = torch.from_numpy(np.concatenate([clusters[k] for k in near]))
            step = max(1, block // len(ci))
            for s in range(0, len(ti), step):
                part = ti[s : s + step]
                acc.index_add_(1, t_lab[part], _solid_angles(t_tri[part], q))
        out[torch.from_numpy(ci)] = acc
    return (out / (4 * math.pi)).numpy()


def inside(verts: np.ndarray, faces: np.ndarray, points: np.ndarray,
           labels: np.ndarray | None = None) -> np.ndarray:
    """Inside test [P] bool: some body's ``|winding number| > 0.5``."""
    return np.abs(winding_numbers(verts, faces, points, labels)).max(1) > 0.5


def _ray_batches(verts: np.ndarray, faces: np.ndarray, points: np.ndarray, n_rays: int,
                 seed: int, chunk: int):
    """The mesh's Open3D scene and, per chunk of points, (first point, points in the chunk,
    rays [count * n_rays, 6]): the same ``n_rays`` random unit directions from every point."""
    import open3d as o3d
    import open3d.core as o3c

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3c.Tensor(np.asarray(verts, np.float32)),
                        o3c.Tensor(np.asarray(faces, np.uint32)))
    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(n_rays, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    pts = np.asarray(points, np.float32)
    step = max(1, chunk // n_rays)
    for s in range(0, len(pts), step):
        p = pts[s : s + step]
        rays = np.concatenate([np.repeat(p, n_rays, 0), np.tile(dirs, (len(p), 1))], 1)
        yield scene, s, len(p), o3c.Tensor(rays.astype(np.float32))


def visibility_outside(verts: np.ndarray, faces: np.ndarray, points: np.ndarray,
                       n_rays: int = 64, seed: int = 0, chunk: int = 1 << 21) -> np.ndarray:
    """Fraction [P] of ``n_rays`` random rays from each point that escape the mesh without
    hitting it (Open3D/Embree ray casting). An independent inside/outside reference: a point
    inside a part sees surface in (nearly) every direction, one outside sees the sky in a
    good share of them, whatever the orientation of the triangles."""
    out = np.empty(len(points))
    for scene, s, m, rays in _ray_batches(verts, faces, points, n_rays, seed, chunk):
        t = scene.cast_rays(rays)["t_hit"].numpy()
        out[s : s + m] = np.isinf(t).reshape(m, n_rays).mean(1)
    return out


def parity_odd(verts: np.ndarray, faces: np.ndarray, points: np.ndarray,
               labels: np.ndarray | None = None, n_rays: int = 32, seed: int = 0,
               chunk: int = 1 << 20) -> np.ndarray:
    """Fraction [P, B] of ``n_rays`` random rays from each point that cross body b an odd
    number of times (Open3D/Embree, every hit listed): Nooruddin and Turk's (2003) parity
    vote over many directions, an inside/outside reference for polygon soup.

    One ray's parity is wrong wherever it leaves through a hole; a majority over directions
    is right as long as the holes subtend less than half of them. It uses only crossing
    counts, neither solid angles nor the orientation of the triangles (which the winding
    number sums), and it calls a point outside in a concave pocket however few rays escape
    (where the visibility vote errs). Per body, as the winding number, so that overlapping
    parts do not cancel; a point is inside when some body's fraction exceeds 0.5.
    """
    lab = np.zeros(len(faces), np.int64) if labels is None else np.asarray(labels, np.int64)
    n_body = int(lab.max()) + 1 if len(lab) else 1
    out = np.empty((len(points), n_body))
    for scene, s, m, rays in _ray_batches(verts, faces, points, n_rays, seed, chunk):
        hits = scene.list_intersections(rays)
        ray = hits["ray_ids"].numpy().astype(np.int64)
        body = lab[hits["primitive_ids"].numpy().astype(np.int64)]
        t = hits["t_hit"].numpy()
        # A ray through a shared edge or vertex is reported once per triangle there: one
        # crossing. Hits of one body on one ray closer than 1e-6 count once.
        order = np.lexsort((t, body, ray))
        ray, body, t = ray[order], body[order], t[order]
        dup = np.zeros(len(t), bool)
        dup[1:] = (ray[1:] == ray[:-1]) & (body[1:] == body[:-1]) & (t[1:] - t[:-1] < 1e-6)
        counts = np.bincount(ray[~dup] * n_body + body[~dup], minlength=m * n_rays * n_body)
        out[s : s + m] = (counts.reshape(m, n_rays, n_body) % 2).mean(1)
    return out
