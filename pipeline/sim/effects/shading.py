"""``shading``: Lambertian reflection of the scene's light plus ambient, on object pixels.

Needs ``image`` (the albedo from ``color``); changes only the object's pixels of it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import SimConfigError
from .registry import register


@dataclass
class ShadingConfig:
    normals: str = "smooth"  # smooth: vertex normals by barycentrics | flat: face normals

    def __post_init__(self):
        if self.normals not in ("smooth", "flat"):
            raise SimConfigError(f"scene.params.shading.normals must be smooth or flat, got {self.normals!r}")


@register("shading", ShadingConfig, needs={"image"})
def apply(seq, cfg: ShadingConfig, rng) -> None:
    light = seq.scene.light
    to_light = np.asarray(light.direction, dtype=np.float64)
    to_light /= np.linalg.norm(to_light)
    mesh = seq.mesh
    for frame in seq.frames:
        h = frame.hits
        m = h.hit
        if cfg.normals == "smooth":
            n = h.interpolate(mesh.faces, mesh.vertex_normals)[m]
            n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        else:
            n = mesh.face_normals[h.face[m]]
        # Face the viewer: open or inconsistently wound meshes show their back faces too.
        n *= -np.sign((n * h.dirs[m]).sum(1, keepdims=True) + 1e-12)
        lit = light.ambient + light.diffuse * np.clip(n @ to_light, 0.0, None)
        frame.image[m] *= lit[:, None].astype(np.float32)
