"""The shape placed in the world, and exact ray casts of it with Open3D's RaycastingScene.

Throughput (Open3D 0.20, 2 CPU cores, 320x240 rays through dist_core's Camera.rays, a
47k-face mesh, other jobs sharing the cores): about 85 views/s including ray generation and
per-pixel bookkeeping (the bare ``cast_rays`` is ~5 ms of each 12 ms); ``meta.json`` records the
rate of every run under ``timings.raycast_fps``.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch

from dist_core import Camera

from .config import PlacementConfig


@dataclass
class PlacedMesh:
    """Canonical mesh and the similarity canonical -> world, ``x_w = s R x_c + t``."""

    canonical: np.ndarray  # [V, 3] float64, canonical frame
    faces: np.ndarray  # [F, 3] int64
    scale: float
    R: np.ndarray  # [3, 3]
    t: np.ndarray  # [3]

    @cached_property
    def world(self) -> np.ndarray:  # [V, 3]
        return self.scale * self.canonical @ self.R.T + self.t

    @cached_property
    def centre(self) -> np.ndarray:  # [3] world bounding-box centre: where cameras look
        return (self.world.min(0) + self.world.max(0)) / 2

    @cached_property
    def face_normals(self) -> np.ndarray:  # [F, 3] world, unit, by the faces' winding
        a, b, c = (self.world[self.faces[:, k]] for k in range(3))
        n = np.cross(b - a, c - a)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    @cached_property
    def vertex_normals(self) -> np.ndarray:  # [V, 3] world, area-weighted, unit
        import trimesh

        mesh = trimesh.Trimesh(self.world, self.faces, process=False)
        return np.asarray(mesh.vertex_normals, dtype=np.float64)


def place(verts: np.ndarray, faces: np.ndarray, cfg: PlacementConfig) -> PlacedMesh:
    yaw = np.deg2rad(cfg.yaw_deg)
    R = np.array([[np.cos(yaw), 0.0, np.sin(yaw)], [0.0, 1.0, 0.0], [-np.sin(yaw), 0.0, np.cos(yaw)]])
    t = np.asarray(cfg.translation, dtype=np.float64).reshape(3).copy()
    if cfg.on_ground:
        t[1] -= (cfg.scale * verts @ R.T)[:, 1].min()
    return PlacedMesh(verts, faces, float(cfg.scale), R, t)


@dataclass
class Hits:
    """The object ray cast of one view, per pixel [H, W, ...] in row-major order."""

    origin: np.ndarray  # [3] camera centre, world
    dirs: np.ndarray  # [H, W, 3] unit ray directions, world
    dz: np.ndarray  # [H, W] camera-frame z of each unit direction: z-depth = t * dz
    t: np.ndarray  # [H, W] distance along the ray, inf on a miss
    face: np.ndarray  # [H, W] int64 triangle index, -1 on a miss
    bary: np.ndarray  # [H, W, 2] barycentric weights of the triangle's 2nd and 3rd vertex

    @property
    def hit(self) -> np.ndarray:  # [H, W] bool
        return self.face >= 0

    @property
    def zdepth(self) -> np.ndarray:  # [H, W] float32, 0 on a miss
        return np.where(self.hit, self.t * self.dz, 0.0).astype(np.float32)

    def interpolate(self, faces: np.ndarray, values: np.ndarray) -> np.ndarray:
        """Per-vertex ``values`` [V, C] at the hit points -> [H, W, C], 0 on a miss."""
        out = np.zeros((*self.face.shape, values.shape[1]), dtype=np.float64)
        m = self.hit
        tri = faces[self.face[m]]  # [N, 3]
        u, v = self.bary[m, 0:1], self.bary[m, 1:2]
        out[m] = (1 - u - v) * values[tri[:, 0]] + u * values[tri[:, 1]] + v * values[tri[:, 2]]
        return out


class RayCaster:
    """Exact first hits of the world-frame mesh (Open3D ``RaycastingScene``)."""

    def __init__(self, mesh: PlacedMesh):
        import open3d as o3d

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(mesh.world.astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
        )

    def cast(self, cam: Camera, dirs_cam: np.ndarray | None = None) -> Hits:
        """One view (``cam.B == 1``): rays through every pixel centre of the pinhole camera,
        or along ``dirs_cam`` [H*W, 3] (camera frame, row-major pixels; a distorting lens)."""
        assert cam.B == 1, "cast one view at a time"
        H, W = cam.size
        if dirs_cam is None:
            with torch.no_grad():
                o, d, dz = cam.rays()
            d = d[0].double().numpy()
        else:
            u = dirs_cam / np.linalg.norm(dirs_cam, axis=1, keepdims=True)
            d, dz = u @ cam.R[0].double().numpy(), u[None, :, 2]  # world = R^T u, as rows
        o = cam.centers[0].double().numpy()
        rays = np.concatenate([np.broadcast_to(o, d.shape), d], axis=1).astype(np.float32)
        ans = self.scene.cast_rays(self._o3d.core.Tensor(rays))
        face = ans["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(ans["t_hit"].numpy())
        face[~hit] = -1
        return Hits(
            origin=o,
            dirs=d.reshape(H, W, 3),
            dz=np.asarray(dz[0], dtype=np.float64).reshape(H, W),
            t=ans["t_hit"].numpy().astype(np.float64).reshape(H, W),
            face=face.reshape(H, W),
            bary=ans["primitive_uvs"].numpy().astype(np.float64).reshape(H, W, 2),
        )

    def occluded(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Whether rays [N, 3] + [N, 3] meet the mesh at all (shadow rays) -> [N] bool."""
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        return self.scene.test_occlusions(self._o3d.core.Tensor(rays)).numpy().astype(bool)
