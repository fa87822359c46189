"""Exact SDF primitives the procedural categories need beyond ``dist_core.analytic``, and a
part builder that places them and tracks the bounds needed for DeepSDF's normalisation.

All fields follow the field protocol (points [P, 3] -> sdf [P], negative inside). The
formulas are the exact Euclidean distances (Quilez's capped cylinder, capped cone and round
cone), so the union of parts is exact outside and its sign is exact everywhere; inside,
where parts overlap, the union's ``min`` underestimates the depth, which the clamped
(0.1) DeepSDF target barely sees.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from dist_core import analytic
from dist_core.camera import rotation_y_to
from dist_core.field import Field

BUFFER = 1.03  # DeepSDF's normalisation: max distance from the bbox centre is 1 / 1.03


def _norm2(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return torch.sqrt(x * x + y * y)


class Cylinder(Field):
    """Cylinder around the local y axis: ``radius``, ``half_height``, edges rounded by
    ``rounding`` (<= both)."""

    def __init__(self, radius: float, half_height: float, rounding: float = 0.0):
        super().__init__()
        self.r, self.h, self.rb = float(radius), float(half_height), float(rounding)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        dx = _norm2(points[:, 0], points[:, 2]) - self.r + self.rb
        dy = points[:, 1].abs() - self.h + self.rb
        inside = torch.maximum(dx, dy).clamp(max=0)
        return inside + _norm2(dx.clamp(min=0), dy.clamp(min=0)) - self.rb


class Cone(Field):
    """Capped cone around the local y axis from y = -h (radius ``r_bottom``) to y = +h
    (``r_top``)."""

    def __init__(self, r_bottom: float, r_top: float, half_height: float):
        super().__init__()
        self.r1, self.r2, self.h = float(r_bottom), float(r_top), float(half_height)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        qx = _norm2(points[:, 0], points[:, 2])
        qy = points[:, 1]
        h, r1, r2 = self.h, self.r1, self.r2
        k2x, k2y = r2 - r1, 2.0 * h
        rr = torch.where(qy < 0, torch.full_like(qy, r1), torch.full_like(qy, r2))
        cax = qx - torch.minimum(qx, rr)
        cay = qy.abs() - h
        s = (((r2 - qx) * k2x + (h - qy) * k2y) / (k2x * k2x + k2y * k2y)).clamp(0.0, 1.0)
        cbx = qx - r2 + k2x * s
        cby = qy - h + k2y * s
        sign = torch.where((cbx < 0) & (cay < 0), -torch.ones_like(qx), torch.ones_like(qx))
        return sign * torch.sqrt(torch.minimum(cax * cax + cay * cay, cbx * cbx + cby * cby))


class RoundCone(Field):
    """Two balls (radius ``r_a`` at local y = 0, ``r_b`` at y = ``length``) and the cone
    tangent to both: a tapered capsule (fuselages, nacelles, turned legs)."""

    def __init__(self, r_a: float, r_b: float, length: float):
        super().__init__()
        if abs(r_a - r_b) >= length:
            raise ValueError("RoundCone: one ball contains the other")
        self.r1, self.r2, self.h = float(r_a), float(r_b), float(length)
        self.b = (self.r1 - self.r2) / self.h
        self.a = math.sqrt(1.0 - self.b * self.b)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        qx = _norm2(points[:, 0], points[:, 2])
        qy = points[:, 1]
        a, b, h = self.a, self.b, self.h
        k = -b * qx + a * qy
        d_a = _norm2(qx, qy) - self.r1
        d_b = _norm2(qx, qy - h) - self.r2
        d_side = a * qx + b * qy - self.r1
        return torch.where(k < 0, d_a, torch.where(k > a * h, d_b, d_side))


def rotation(axis: str, degrees: float) -> np.ndarray:
    """Right-handed rotation [3, 3] about a coordinate axis."""
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    if axis == "y":
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    raise ValueError(f"axis must be x, y or z, got {axis!r}")


_RIM = np.stack([np.cos(np.linspace(0, 2 * np.pi, 24, endpoint=False)),
                 np.zeros(24), np.sin(np.linspace(0, 2 * np.pi, 24, endpoint=False))], 1)


@dataclass
class Parts:
    """Builds a union of placed primitives in design units, keeping for each part a set of
    balls (centres [k, 3], radii [k]) that bounds it tightly, for the bbox and the max
    distance from its centre.

    ``frame`` (R [3, 3], origin [3]) places every part added while it is set:
    ``x = R @ x_part + origin``; it groups parts (a tilted backrest, a swept wing).
    """

    fields: list[Field] = field(default_factory=list)
    centres: list[np.ndarray] = field(default_factory=list)
    radii: list[np.ndarray] = field(default_factory=list)
    frame: tuple[np.ndarray, np.ndarray] = (np.eye(3), np.zeros(3))

    def _add(self, f: Field, R: np.ndarray, t, local_pts: np.ndarray, local_r: np.ndarray) -> None:
        FR, Fo = self.frame
        Rw = FR @ R
        tw = FR @ np.asarray(t, float) + Fo
        self.fields.append(analytic.Transformed(f, R=torch.tensor(Rw, dtype=torch.float32),
                                                t=torch.tensor(tw, dtype=torch.float32)))
        self.centres.append(local_pts @ Rw.T + tw)
        self.radii.append(local_r)

    def box(self, half, centre, R=None, rounding: float = 0.0) -> None:
        half = np.asarray(half, float)
        R = np.eye(3) if R is None else R
        f = (analytic.RoundedBox(half.tolist(), radius=rounding) if rounding > 0
             else analytic.Box(half.tolist()))
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
        self._add(f, R, centre, corners, np.zeros(8))

    def cylinder(self, radius: float, half_height: float, centre, R=None, rounding: float = 0.0) -> None:
        """Axis along local y unless ``R`` turns it."""
        R = np.eye(3) if R is None else R
        rims = np.concatenate([_RIM * radius + [0, -half_height, 0], _RIM * radius + [0, half_height, 0]])
        self._add(Cylinder(radius, half_height, rounding), R, centre, rims, np.zeros(len(rims)))

    def cone(self, r_bottom: float, r_top: float, half_height: float, centre, R=None) -> None:
        R = np.eye(3) if R is None else R
        rims = np.concatenate([_RIM * r_bottom + [0, -half_height, 0], _RIM * r_top + [0, half_height, 0]])
        self._add(Cone(r_bottom, r_top, half_height), R, centre, rims, np.zeros(len(rims)))

    def round_cone(self, a, b, r_a: float, r_b: float) -> None:
        """From ball (``a``, ``r_a``) to ball (``b``, ``r_b``); a capsule when the radii match."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        length = float(np.linalg.norm(b - a))
        R = rotation_y_to((b - a) / length)
        self._add(RoundCone(r_a, r_b, length), R, a, np.array([[0, 0, 0], [0, length, 0.0]]),
                  np.array([r_a, r_b]))

    def bounds(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(bbox min [3], bbox max [3], max distance from the bbox centre), design units."""
        c = np.concatenate(self.centres)
        r = np.concatenate(self.radii)
        lo, hi = (c - r[:, None]).min(0), (c + r[:, None]).max(0)
        centre = (lo + hi) / 2
        return lo, hi, float((np.linalg.norm(c - centre, axis=1) + r).max())

    def normalised(self) -> tuple[Field, np.ndarray, float]:
        """The union in the canonical frame (bbox centre at 0, max distance 1 / 1.03), with
        the (centre [3], scale) that map design units there: ``x_c = scale * (x - centre)``."""
        lo, hi, reach = self.bounds()
        centre = (lo + hi) / 2
        scale = 1.0 / (BUFFER * reach)
        f = analytic.Transformed(analytic.Union(*self.fields),
                                 t=torch.tensor(-scale * centre, dtype=torch.float32), scale=scale)
        return f, centre, scale
