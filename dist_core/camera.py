"""Pinhole cameras, rays, and the exponential maps used to optimise poses and similarities.

Conventions (the same as OpenCV and COLMAP; docs/conventions.md):
- intrinsics ``K = (fx, fy, cx, cy)`` in pixels; pixel (row i, column j) has its centre at
  ``(u, v) = (j + 0.5, i + 0.5)``;
- world-to-camera ``x_c = R x_w + t``; camera axes x right, y down, z forward;
- depth is z in the camera frame, not distance along the ray.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from .field import Field, marching


def _skew(w: torch.Tensor) -> torch.Tensor:  # [..., 3] -> [..., 3, 3]
    z = torch.zeros_like(w[..., 0])
    return torch.stack(
        [z, -w[..., 2], w[..., 1], w[..., 2], z, -w[..., 0], -w[..., 1], w[..., 0], z], dim=-1
    ).reshape(*w.shape[:-1], 3, 3)


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Axis-angle ``w`` [..., 3] -> rotation [..., 3, 3] (Rodrigues).

    The coefficients sin(a)/a and (1 - cos a)/a^2 switch to their Taylor series below
    a^2 = 1e-6 so values and gradients stay exact and finite at (and near) zero angle.
    """
    a2 = (w * w).sum(-1, keepdim=True)[..., None]  # [..., 1, 1]
    small = a2 < 1e-6
    a2_safe = torch.where(small, torch.ones_like(a2), a2)
    a = a2_safe.sqrt()
    c1 = torch.where(small, 1 - a2 / 6 + a2 * a2 / 120, torch.sin(a) / a)
    c2 = torch.where(small, 0.5 - a2 / 24 + a2 * a2 / 720, (1 - torch.cos(a)) / a2_safe)
    W = _skew(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(W)
    return eye + c1 * W + c2 * (W @ W)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation [..., 3, 3] -> axis-angle [..., 3], the inverse of so3_exp up to angle pi."""
    v = torch.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    # atan2(sin, cos) stays exact at tiny angles, where acos of a clamped cosine does not.
    sin2 = (v * v).sum(-1)
    sin = 0.5 * torch.where(sin2 > 0, sin2, torch.ones_like(sin2)).sqrt() * (sin2 > 0)
    a = torch.atan2(sin, (R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2)
    small = a < 1e-4
    s = torch.where(small, 0.5 + a * a / 12, a / (2 * torch.where(small, torch.ones_like(sin), sin)))
    w = v * s[..., None]
    # Near pi the antisymmetric part vanishes; the axis is then the dominant column of
    # (R + I) / 2 = k k^T, signed like the (small) antisymmetric part.
    near_pi = a > math.pi - 1e-3
    if near_pi.any():
        B = (R + torch.eye(3, dtype=R.dtype, device=R.device)) / 2
        j = B.diagonal(dim1=-2, dim2=-1).argmax(-1)
        col = torch.gather(B, -1, j[..., None, None].expand(*B.shape[:-1], 1))[..., 0]
        k = col / col.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        k = torch.where(((k * v).sum(-1, keepdim=True) < 0), -k, k)
        w = torch.where(near_pi[..., None], k * a[..., None], w)
    return w


def rotation_y_to(u: np.ndarray) -> np.ndarray:
    """A rotation [3, 3] taking the local y axis to the unit vector ``u`` [3]."""
    y = np.array([0.0, 1.0, 0.0])
    v = np.cross(y, u)
    s, c = np.linalg.norm(v), float(y @ u)
    if s < 1e-12:
        # u = +-y: the cross product gives no axis; a half turn about x takes y to -y.
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    ang = math.atan2(s, c)
    return np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * (K @ K)


@dataclass
class Sim3:
    """Similarity canonical -> world, ``x_w = s R x_c + t``, stored as tangent parameters.

    ``log_scale`` [1], ``rot`` [3] (axis-angle), ``trans`` [3]; optimise these directly.
    """

    log_scale: torch.Tensor
    rot: torch.Tensor
    trans: torch.Tensor

    @classmethod
    def identity(cls, dtype=torch.float32, device=None) -> "Sim3":
        z = lambda n: torch.zeros(n, dtype=dtype, device=device)  # noqa: E731
        return cls(z(1), z(3), z(3))

    @classmethod
    def from_matrix(cls, s: float, R: torch.Tensor, t: torch.Tensor) -> "Sim3":
        R = torch.as_tensor(R, dtype=torch.float32)
        return cls(torch.log(torch.tensor([float(s)])), so3_log(R), torch.as_tensor(t, dtype=R.dtype).reshape(3))

    def to(self, device=None) -> "Sim3":
        """The same similarity with its parameters on ``device`` (new leaf tensors)."""
        return Sim3(*(p.detach().to(device) for p in (self.log_scale, self.rot, self.trans)))

    @property
    def scale(self) -> torch.Tensor:
        return self.log_scale.exp()

    @property
    def R(self) -> torch.Tensor:
        return so3_exp(self.rot)

    def apply(self, x: torch.Tensor) -> torch.Tensor:  # canonical [..., 3] -> world [..., 3]
        return self.scale * x @ self.R.T + self.trans

    def inverse_apply(self, x: torch.Tensor) -> torch.Tensor:  # world [..., 3] -> canonical
        return (x - self.trans) @ self.R / self.scale

    def parameters(self) -> list[torch.Tensor]:
        return [self.log_scale, self.rot, self.trans]


@dataclass
class Camera:
    """A batch of B pinhole views sharing one image size.

    K: [B, 4] (fx, fy, cx, cy) pixels; R: [B, 3, 3] and t: [B, 3] world-to-camera;
    size: (H, W). All tensors may require grad (pose optimisation).
    """

    K: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    size: tuple[int, int]

    def __post_init__(self):
        B = self.R.shape[0]
        assert self.K.shape == (B, 4), f"K must be [B, 4], got {tuple(self.K.shape)}"
        assert self.R.shape == (B, 3, 3) and self.t.shape == (B, 3), "R [B,3,3], t [B,3]"
        self.size = (int(self.size[0]), int(self.size[1]))

    # ---- construction -------------------------------------------------------------------
    @staticmethod
    def intrinsics(K, B: int | None = None, dtype=torch.float32) -> torch.Tensor:
        """Accept (fx, fy, cx, cy), a 3x3 matrix, or batches of either -> [B, 4]."""
        K = torch.as_tensor(K, dtype=dtype)
        if K.shape[-2:] == (3, 3):
            K = torch.stack([K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]], -1)
        K = K.reshape(-1, 4)
        if B is not None and K.shape[0] == 1:
            K = K.expand(B, 4)
        return K

    @classmethod
    def look_at(cls, eye, target, up, K, size, dtype=torch.float32) -> "Camera":
        """Views at ``eye`` [B, 3] (or [3]) looking at ``target``; ``up`` points up in the image."""
        eye = torch.as_tensor(eye, dtype=dtype).reshape(-1, 3)
        B = eye.shape[0]
        target = torch.as_tensor(target, dtype=dtype).reshape(-1, 3).expand(B, 3)
        up = torch.as_tensor(up, dtype=dtype).reshape(-1, 3).expand(B, 3)
        z = torch.nn.functional.normalize(target - eye, dim=-1)
        # OpenCV: y points down in the image, so the world "up" maps to -y.
        x = torch.linalg.cross(z, up, dim=-1)
        if (x.norm(dim=-1) < 1e-8).any():
            raise ValueError("look_at: viewing direction is parallel to up")
        x = torch.nn.functional.normalize(x, dim=-1)
        y = torch.linalg.cross(z, x, dim=-1)
        R = torch.stack([x, y, z], dim=1)  # rows are camera axes in world coords
        t = -(R @ eye[..., None])[..., 0]
        return cls(cls.intrinsics(K, B, dtype), R, t, size)

    @classmethod
    def unit_sphere_views(cls, size: int, azimuths_deg=(35.0,), elevation_deg: float = 20.0,
                          distance: float = 2.2) -> "Camera":
        """Square ``size`` x ``size`` views of the origin, one per azimuth (degrees about y,
        0 = on +z), y up, centres at ``distance``; the focal length makes the unit bounding
        sphere just fit the frame (its silhouette touches the image's edges)."""
        el = math.radians(elevation_deg)
        azs = [math.radians(a) for a in azimuths_deg]
        eyes = [[distance * math.cos(el) * math.sin(az), distance * math.sin(el), distance * math.cos(el) * math.cos(az)]
                for az in azs]
        half = math.asin(1.0 / distance)  # half the angle the unit sphere subtends
        f = 0.5 * size / math.tan(half)
        return cls.look_at(eyes, [0, 0, 0], [0, 1, 0], (f, f, size / 2, size / 2), (size, size))

    @classmethod
    def from_fov(cls, eye, target, up, fov_deg: float, size, dtype=torch.float32) -> "Camera":
        H, W = size
        f = 0.5 * W / torch.tan(torch.deg2rad(torch.tensor(fov_deg / 2, dtype=torch.float64))).item()
        return cls.look_at(eye, target, up, (f, f, W / 2, H / 2), size, dtype)

    # ---- basic properties ---------------------------------------------------------------
    @property
    def B(self) -> int:
        return self.R.shape[0]

    @property
    def centers(self) -> torch.Tensor:  # [B, 3] camera centres in world coordinates
        return -(self.R.transpose(1, 2) @ self.t[..., None])[..., 0]

    def __getitem__(self, idx) -> "Camera":
        idx = torch.as_tensor(idx).reshape(-1)
        return Camera(self.K[idx], self.R[idx], self.t[idx], self.size)

    def to(self, device=None, dtype=None) -> "Camera":
        return Camera(self.K.to(device, dtype), self.R.to(device, dtype), self.t.to(device, dtype), self.size)

    def validate(self) -> None:
        """Raise ValueError naming the view for unusable intrinsics (fx = 0 gives NaN rays)."""
        H, W = self.size
        if H <= 0 or W <= 0:
            raise ValueError(f"camera: image size must be positive, got {H}x{W}")
        fx, fy = self.K[:, 0], self.K[:, 1]
        bad = ~(torch.isfinite(self.K).all(-1) & (fx.abs() > 1e-12) & (fy.abs() > 1e-12))
        if bad.any():
            i = int(bad.nonzero()[0])
            raise ValueError(f"camera: degenerate intrinsics in view {i}: K = {self.K[i].tolist()} (fx, fy must be non-zero)")
        bad = ~(torch.isfinite(self.R).flatten(1).all(-1) & torch.isfinite(self.t).all(-1))
        if bad.any():
            raise ValueError(f"camera: pose contains NaN or inf in view {int(bad.nonzero()[0])}")

    # ---- image-size changes ---------------------------------------------------------------
    def resize(self, size: tuple[int, int]) -> "Camera":
        """Same views at another resolution; K scales with the continuous pixel coordinates."""
        H, W = self.size
        sy, sx = size[0] / H, size[1] / W
        s = torch.tensor([sx, sy, sx, sy], dtype=self.K.dtype, device=self.K.device)
        return replace(self, K=self.K * s, size=tuple(size))

    def scaled(self, factor: float) -> "Camera":
        H, W = self.size
        return self.resize((max(1, round(H * factor)), max(1, round(W * factor))))

    # ---- rays and projection ------------------------------------------------------------
    def pixel_grid(self) -> torch.Tensor:
        """Pixel centres [H, W, 2] as (u, v)."""
        H, W = self.size
        v, u = torch.meshgrid(
            torch.arange(H, dtype=self.K.dtype, device=self.K.device) + 0.5,
            torch.arange(W, dtype=self.K.dtype, device=self.K.device) + 0.5,
            indexing="ij",
        )
        return torch.stack([u, v], -1)

    def rays(self, uv: torch.Tensor | None = None):
        """Rays through pixel coordinates ``uv`` [B, N, 2] (default: every pixel centre).

        Returns origins [B, N, 3] and unit directions [B, N, 3] in the world frame, and
        ``dz`` [B, N]: the z component of the unit direction in the camera frame, so that
        z-depth = distance along the ray * dz. Differentiable w.r.t. K, R, t.
        """
        if uv is None:
            uv = self.pixel_grid().reshape(1, -1, 2).expand(self.B, -1, -1)
        fx, fy, cx, cy = (self.K[:, i, None] for i in range(4))
        d_cam = torch.stack([(uv[..., 0] - cx) / fx, (uv[..., 1] - cy) / fy, torch.ones_like(uv[..., 0])], -1)
        d_cam = d_cam / d_cam.norm(dim=-1, keepdim=True)
        d = d_cam @ self.R  # R^T d_cam, batched as row vectors
        o = self.centers[:, None, :].expand_as(d)
        return o, d, d_cam[..., 2]

    def world_to_camera(self, x: torch.Tensor) -> torch.Tensor:  # [B, N, 3] -> [B, N, 3]
        return x @ self.R.transpose(1, 2) + self.t[:, None, :]

    def project(self, x: torch.Tensor):
        """World points [B, N, 3] -> pixel coordinates (u, v) [B, N, 2] and z-depth [B, N]."""
        xc = self.world_to_camera(x)
        z = xc[..., 2]
        zs = torch.where(z.abs() < 1e-9, torch.full_like(z, 1e-9), z)
        fx, fy, cx, cy = (self.K[:, i, None] for i in range(4))
        return torch.stack([fx * xc[..., 0] / zs + cx, fy * xc[..., 1] / zs + cy], -1), z

    # ---- pose updates -------------------------------------------------------------------
    def updated(self, delta: torch.Tensor) -> "Camera":
        """Left-multiplied pose update ``T' = exp(delta) T`` with delta [B, 6] = (w, v).

        Rotation by so3_exp (exact near zero), translation added in the camera frame, so
        delta = 0 is the identity and gradients w.r.t. delta are well conditioned there.
        """
        dR = so3_exp(delta[:, :3])
        return replace(self, R=dR @ self.R, t=(dR @ self.t[..., None])[..., 0] + delta[:, 3:])


class _FixedSim3(Sim3):
    """A similarity whose parameters no longer change (the march's detached copy): R and s
    computed once, not at each of the ~75 field calls of a march."""

    def __init__(self, log_scale, rot, trans):
        super().__init__(log_scale, rot, trans)
        self._R, self._s = so3_exp(rot), log_scale.exp()

    @property
    def R(self) -> torch.Tensor:
        return self._R

    @property
    def scale(self) -> torch.Tensor:
        return self._s


# Settings of a tracer config that are lengths in the field's units (``SimilarityField.bounded``).
_LENGTHS = ("clamp", "threshold", "min_thickness", "coarse_threshold", "refine_max")


class SimilarityField(Field):
    """A canonical field seen in the world through ``x_w = s R x_c + t``.

    f_w(x) = s * f_c(R^T (x - t) / s) stays a distance when f_c is one; gradients reach the
    similarity's tangent parameters and the canonical field's (the code).
    """

    def __init__(self, field, sim: Sim3):
        super().__init__()
        self.field, self.sim = field, sim

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # world [P, 3] -> [P]
        return self.sim.scale.to(x) * self.field(self.sim.inverse_apply(x.to(self.sim.trans.dtype)).to(x.dtype))

    def for_marching(self, dtype):
        inner = marching(self.field, dtype)
        return SimilarityField(inner, _FixedSim3(*(p.detach() for p in self.sim.parameters())))

    def bounded(self, cfg, radius: float = 1.0):
        """``cfg`` (a MarchConfig or TracerConfig, same type back) bounded by the world image
        of the canonical sphere, with its lengths (step clamp, thresholds, thinnest part,
        refined |f|) read as canonical units and scaled to the world's.

        The settings are the canonical field's (DeepSDF's clamp 0.1 is where the prior stops
        being a distance); world values are ``s`` times canonical ones. Unscaled, a world of
        scale 3 (COLMAP's arbitrary units) stepped a third of the clamp and marched 24 queries
        a ray, and one of scale 0.3 stepped three clamps, past where the field is a distance."""
        s = float(self.sim.scale.detach())
        lengths = {k: getattr(cfg, k) * s for k in _LENGTHS if hasattr(cfg, k)}
        return replace(cfg, bound_radius=s * radius, bound_center=tuple(float(v) for v in self.sim.trans.detach()),
                       **lengths)
