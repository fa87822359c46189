"""Differentiable pieces of an explicit-mesh renderer (the Lin et al.-style baseline).

The mesh is rasterised elsewhere (a ray caster gives, per pixel, the face hit and its
barycentric coordinates); what needs gradients lives here, in torch:

- ``lift``: a pixel's 3D point from its face's vertices and barycentrics, so the point moves
  with the vertices (the rasteriser's coverage itself has no gradient, as in Lin et al.);
- ``iso_vertices``: marching-cubes vertices of a field that move with its parameters (the
  shape code) by the iso-surface derivative (MeshSDF, Remelli et al. 2020): a point of the
  zero set moves along the normal by ``-df/dz / |grad f|`` when z changes;
- ``halfway``: the virtual camera between two views (Lin's photometric loss renders there);
- ``uniform_laplacian`` and ``edge_lengths``: the free-vertex variant's regularisers;
- ``rim_edges``: the silhouette's contour generator seen from a camera (the mask term).
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from .camera import Camera, so3_exp, so3_log

__all__ = ["edge_lengths", "halfway", "iso_vertices", "lift", "mesh_edges", "rim_edges", "uniform_laplacian"]


def lift(verts: torch.Tensor, faces: torch.Tensor, face_id: torch.Tensor, bary: torch.Tensor) -> torch.Tensor:
    """Points on the mesh [N, 3] at faces ``face_id`` [N] (long) with barycentric coordinates
    ``bary`` [N, 2] = (u, v) in the ray caster's convention (Embree's, Open3D's):
    p = (1 - u - v) v0 + u v1 + v v2. verts [V, 3] (any frame), faces [F, 3] long."""
    tri = verts[faces[face_id]]  # [N, 3, 3]
    u, v = bary[:, :1].to(verts.dtype), bary[:, 1:].to(verts.dtype)
    return (1 - u - v) * tri[:, 0] + u * tri[:, 1] + v * tri[:, 2]


def iso_vertices(field, verts: torch.Tensor) -> torch.Tensor:
    """Vertices [V, 3] near the zero set of ``field`` (a callable [P, 3] -> [P] whose parameters
    carry gradients, e.g. a decoder bound to a code) that take those gradients by the
    iso-surface derivative: the same positions (up to rounding), with
    d v / d z = -grad f / |grad f|^2 * df/dz, the motion of the zero set along its normal.
    The vertices themselves take no gradient (marching cubes has none)."""
    x = verts.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        f = field(x).reshape(-1)
        (g,) = torch.autograd.grad(f.sum(), x, retain_graph=True)
    g = g.detach()
    step = g / (g * g).sum(-1, keepdim=True).clamp_min(1e-12)
    return verts.detach() - step * (f - f.detach())[:, None]


def halfway(a: Camera, b: Camera) -> Camera:
    """The camera halfway between views ``a`` and ``b`` (batches of equal size): the rotation
    at half the geodesic between theirs, the centre at the middle of theirs, the mean
    intrinsics, ``a``'s image size."""
    rel = so3_log(a.R.transpose(1, 2) @ b.R)  # [B, 3] from a's orientation to b's (world-to-camera R)
    R = a.R @ so3_exp(0.5 * rel)
    centre = 0.5 * (a.centers + b.centers)
    t = -(R @ centre[..., None])[..., 0]
    return replace(a, K=0.5 * (a.K + b.K), R=R, t=t)


def mesh_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges [E, 2] (sorted vertex pairs) of faces [F, 3] and, for each
    face's three edges (v0v1, v1v2, v2v0), its edge index [F, 3]."""
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    edges, inverse = np.unique(e, axis=0, return_inverse=True)
    return edges, inverse.reshape(-1, 3)


def uniform_laplacian(verts: torch.Tensor, edges: np.ndarray) -> torch.Tensor:
    """Each vertex minus the mean of its neighbours [V, 3] (uniform weights; 0 for a vertex
    without edges). edges [E, 2] from ``mesh_edges``."""
    V = verts.shape[0]
    i = torch.as_tensor(np.concatenate([edges[:, 0], edges[:, 1]]), dtype=torch.long)
    j = torch.as_tensor(np.concatenate([edges[:, 1], edges[:, 0]]), dtype=torch.long)
    total = torch.zeros_like(verts).index_add_(0, i, verts[j])
    deg = torch.zeros(V, dtype=verts.dtype).index_add_(0, i, torch.ones_like(i, dtype=verts.dtype))
    return torch.where(deg[:, None] > 0, verts - total / deg.clamp_min(1)[:, None], torch.zeros_like(verts))


def edge_lengths(verts: torch.Tensor, edges: np.ndarray) -> torch.Tensor:
    """Lengths [E] of the edges [E, 2]."""
    e = torch.as_tensor(edges, dtype=torch.long)
    return (verts[e[:, 0]] - verts[e[:, 1]]).norm(dim=-1)


def rim_edges(verts: np.ndarray, faces: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """Edges [K, 2] of the mesh's contour generator seen from ``centre`` [3] (same frame as
    verts [V, 3]): those between a face turned towards the camera and one turned away. Their
    images outline the silhouette (and its self-occluded inner contours)."""
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    front = ((centre - tri.mean(1)) * n).sum(1) > 0
    edges, by_face = mesh_edges(faces)
    nf = np.zeros(len(edges), np.int64)
    nfront = np.zeros(len(edges), np.int64)
    np.add.at(nf, by_face.reshape(-1), 1)
    np.add.at(nfront, by_face.reshape(-1), np.repeat(front.astype(np.int64), 3))
    # Two faces, one of each side; an open border seen from its front counts as well.
    return edges[((nf == 2) & (nfront == 1)) | ((nf == 1) & (nfront == 1))]
