"""Analytic signed distance fields and CSG combinators.

Convention (shared with :mod:`dist_core.field`): a field maps points ``[P, 3]`` to signed
distances ``[P]``, negative inside, positive outside, zero on the surface. Every numeric
shape parameter is an ``nn.Parameter`` so gradients reach it, and is cast to the points'
dtype/device inside ``forward`` so float64 inputs (gradcheck) and any device work.

Closed-form ``intersect(origins, dirs) -> t`` (first ``t >= 0`` with ``f = 0``, ``inf`` on a
miss, exit distance for rays starting inside) exists for: Sphere, Box, Plate, Union (of
children that have it), Transformed / Scaled / Clamped (of children that have it) and
Constant with a positive value. These are the renderer tests' ground truth.
"""
from __future__ import annotations

from typing import Optional, Sequence, Tuple, Union as _U

import torch
from torch import nn

from .field import Field
from .rays import ray_sphere

__all__ = [
    "Sphere",
    "Box",
    "RoundedBox",
    "Torus",
    "Capsule",
    "Plate",
    "Union",
    "Intersection",
    "Difference",
    "Transformed",
    "Scaled",
    "Clamped",
    "Constant",
    "chair",
]

_Num = _U[float, Sequence[float], torch.Tensor]
_INF = float("inf")


def _param(value: _Num, shape: Tuple[int, ...], name: str) -> nn.Parameter:
    t = torch.as_tensor(value)
    if not t.is_floating_point():
        t = t.to(torch.get_default_dtype())
    t = t.detach().clone()
    if shape == (3,) and t.dim() == 0:
        t = t.expand(3).clone()
    if tuple(t.shape) != shape:
        raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    return nn.Parameter(t)


def _safe_norm(v: torch.Tensor) -> torch.Tensor:
    # Plain norm has an undefined (NaN) gradient at the zero vector, which the box SDF hits
    # for every interior point; this version has gradient 0 there and is exact elsewhere.
    sq = (v * v).sum(-1)
    pos = sq > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return (a * b).sum(-1)


def _first_root(t_in: torch.Tensor, t_out: torch.Tensor) -> torch.Tensor:
    """First t >= 0 on a convex body's boundary given its line interval (inf/-inf = miss)."""
    inf = torch.full_like(t_in, _INF)
    t = torch.where(t_in >= 0, t_in, t_out)
    return torch.where((t_in <= t_out) & (t >= 0), t, inf)


class _Convex(Field):
    """Fields whose ray/line intersection is one interval; lets Union be exact from inside."""

    def _line_interval(self, origins: torch.Tensor, dirs: torch.Tensor):
        raise NotImplementedError

    def intersect(self, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        return _first_root(*self._line_interval(origins, dirs))


class Sphere(_Convex):
    def __init__(self, radius: _Num = 0.5, center: _Num = (0.0, 0.0, 0.0)):
        super().__init__()
        self.radius = _param(radius, (), "radius")
        self.center = _param(center, (3,), "center")

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return _safe_norm(points - self.center.to(points)) - self.radius.to(points)

    def _line_interval(self, origins, dirs):
        t_near, t_far, hit = ray_sphere(origins, dirs, self.radius, self.center)
        # A sphere fully behind the ray still spans an interval on the line, but a negative
        # one never affects first-hit queries, so reporting it as a miss is equivalent.
        return t_near, torch.where(hit, t_far, -t_far)


class Box(_Convex):
    """Axis-aligned box with half extents ``half_size`` around ``center``."""

    def __init__(self, half_size: _Num = (0.5, 0.5, 0.5), center: _Num = (0.0, 0.0, 0.0)):
        super().__init__()
        self.half_size = _param(half_size, (3,), "half_size")
        self.center = _param(center, (3,), "center")

    def _half(self) -> torch.Tensor:
        return self.half_size

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        q = (points - self.center.to(points)).abs() - self._half().to(points)
        return _safe_norm(q.clamp(min=0)) + q.max(-1).values.clamp(max=0)

    def _line_interval(self, origins, dirs):
        h = self._half().to(origins)
        o = origins - self.center.to(origins)
        zero = dirs == 0
        # 1/0 would give (+-h - o) * inf, i.e. NaN when o sits exactly on a slab plane.
        inv = 1.0 / torch.where(zero, torch.ones_like(dirs), dirs)
        t1 = (-h - o) * inv
        t2 = (h - o) * inv
        lo = torch.minimum(t1, t2)
        hi = torch.maximum(t1, t2)
        # A ray parallel to a slab is inside it for all t or for none.
        in_slab = o.abs() <= h
        inf = torch.full_like(lo, _INF)
        lo = torch.where(zero, torch.where(in_slab, -inf, inf), lo)
        hi = torch.where(zero, torch.where(in_slab, inf, -inf), hi)
        t_in = lo.max(-1).values
        t_out = hi.min(-1).values
        miss = t_in > t_out
        return torch.where(miss, inf[:, 0], t_in), torch.where(miss, -inf[:, 0], t_out)


class RoundedBox(Field):
    """Box of outer half extents ``half_size`` whose edges are rounded with ``radius``
    (``radius <= min(half_size)``)."""

    def __init__(self, half_size: _Num = (0.5, 0.5, 0.5), radius: _Num = 0.05,
                 center: _Num = (0.0, 0.0, 0.0)):
        super().__init__()
        self.half_size = _param(half_size, (3,), "half_size")
        self.radius = _param(radius, (), "radius")
        self.center = _param(center, (3,), "center")

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        r = self.radius.to(points)
        q = (points - self.center.to(points)).abs() - self.half_size.to(points) + r
        return _safe_norm(q.clamp(min=0)) + q.max(-1).values.clamp(max=0) - r


class Torus(Field):
    """Torus around the y axis: ring of radius ``major`` in the xz plane, tube ``minor``."""

    def __init__(self, major: _Num = 0.5, minor: _Num = 0.15, center: _Num = (0.0, 0.0, 0.0)):
        super().__init__()
        self.major = _param(major, (), "major")
        self.minor = _param(minor, (), "minor")
        self.center = _param(center, (3,), "center")

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        p = points - self.center.to(points)
        ring = _safe_norm(p[:, [0, 2]]) - self.major.to(points)
        return _safe_norm(torch.stack([ring, p[:, 1]], -1)) - self.minor.to(points)


class Capsule(Field):
    """Segment ``a``-``b`` swept by a ball of ``radius``."""

    def __init__(self, a: _Num = (0.0, -0.3, 0.0), b: _Num = (0.0, 0.3, 0.0), radius: _Num = 0.1):
        super().__init__()
        self.a = _param(a, (3,), "a")
        self.b = _param(b, (3,), "b")
        self.radius = _param(radius, (), "radius")

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        a = self.a.to(points)
        ba = self.b.to(points) - a
        pa = points - a
        h = (_dot(pa, ba) / _dot(ba, ba)).clamp(0.0, 1.0)
        return _safe_norm(pa - h[:, None] * ba) - self.radius.to(points)


class Plate(Box):
    """Thin box: full ``thickness`` along ``normal_axis``; ``half_extent`` gives the half
    sizes along the two other axes, in increasing axis order (e.g. (x, y) for axis 2)."""

    def __init__(self, thickness: _Num = 0.01, half_extent: _Num = (0.5, 0.5),
                 center: _Num = (0.0, 0.0, 0.0), normal_axis: int = 2):
        # Skip Box.__init__: the half size is derived from thickness/half_extent so that
        # gradients land on the plate's own parameters.
        Field.__init__(self)
        if normal_axis not in (0, 1, 2):
            raise ValueError(f"normal_axis must be 0, 1 or 2, got {normal_axis}")
        self.normal_axis = int(normal_axis)
        self.thickness = _param(thickness, (), "thickness")
        self.half_extent = _param(half_extent, (2,), "half_extent")
        self.center = _param(center, (3,), "center")

    def _half(self) -> torch.Tensor:
        others = iter(self.half_extent.unbind(0))
        parts = [self.thickness * 0.5 if i == self.normal_axis else next(others) for i in range(3)]
        return torch.stack(parts)

    @property
    def half_size(self) -> torch.Tensor:  # type: ignore[override]
        return self._half()


class _Combine(Field):
    def __init__(self, *fields: Field):
        super().__init__()
        if not fields:
            raise ValueError(f"{type(self).__name__} needs at least one field")
        self.fields = nn.ModuleList(fields)

    def _all(self, points: torch.Tensor) -> torch.Tensor:
        return torch.stack([f(points) for f in self.fields], 0)


class Union(_Combine):
    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self._all(points).min(0).values

    def intersect(self, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        """Exact when every child is convex with a closed form (Sphere/Box/Plate, possibly
        Transformed/Clamped/positively Scaled); otherwise the min of the children's hits,
        which is exact for origins outside every child."""
        intervals = [_interval_of(f, origins, dirs) for f in self.fields]
        if any(iv is None for iv in intervals):
            return torch.stack([f.intersect(origins, dirs) for f in self.fields], 0).min(0).values
        t_in = torch.stack([iv[0] for iv in intervals], 0)
        t_out = torch.stack([iv[1] for iv in intervals], 0)
        # From inside, the union's surface is where the chain of overlapping children ends;
        # each pass extends the chain by at least one child, so len(fields) passes do.
        # A child that merely touches the chain end continues it: f has a zero there but no
        # sign change, i.e. an interior face, not a surface. At t = 0 only strict containment
        # counts, so an origin on the surface keeps t = 0.
        t_cur = torch.zeros_like(origins[:, 0])
        for _ in range(len(self.fields)):
            covering = torch.where(t_cur > 0, t_in <= t_cur, t_in < t_cur) & (t_cur < t_out)
            reach = torch.where(covering, t_out, torch.full_like(t_out, -_INF)).max(0).values
            t_cur = torch.maximum(t_cur, reach)
        entry = torch.where(t_in >= 0, t_in, torch.full_like(t_in, _INF)).min(0).values
        return torch.where(t_cur > 0, t_cur, entry)


class Intersection(_Combine):
    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self._all(points).max(0).values


class Difference(_Combine):
    """``a`` minus ``b``."""

    def __init__(self, a: Field, b: Field):
        super().__init__(a, b)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return torch.maximum(self.fields[0](points), -self.fields[1](points))


def _interval_of(field: Field, origins, dirs):
    hook = getattr(field, "_line_interval", None)
    return None if hook is None else hook(origins, dirs)


class Transformed(Field):
    """Child placed by ``x_world = scale * R @ x_local + t``; stays an exact distance."""

    def __init__(self, field: Field, R: Optional[torch.Tensor] = None,
                 t: Optional[_Num] = None, scale: _Num = 1.0):
        super().__init__()
        self.field = field
        if R is None:
            R = torch.eye(3)
        R = torch.as_tensor(R)
        if not R.is_floating_point():
            R = R.to(torch.get_default_dtype())
        R = R.detach().clone()
        if R.shape != (3, 3):
            raise ValueError(f"R must be (3, 3), got {tuple(R.shape)}")
        eye = torch.eye(3, dtype=R.dtype)
        # Only orthogonal maps keep distances (and unit ray directions) intact.
        if not torch.allclose(R.T @ R, eye, atol=1e-4):
            raise ValueError("R must be a rotation (orthonormal)")
        self.register_buffer("R", R)
        self.t = _param((0.0, 0.0, 0.0) if t is None else t, (3,), "t")
        self.scale = _param(scale, (), "scale")

    def to_local(self, points: torch.Tensor) -> torch.Tensor:
        # Row-vector form of R^T (x - t) / scale.
        return ((points - self.t.to(points)) @ self.R.to(points)) / self.scale.to(points)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.scale.to(points) * self.field(self.to_local(points))

    def _local_rays(self, origins, dirs):
        return self.to_local(origins), dirs @ self.R.to(dirs)

    def intersect(self, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        return self.field.intersect(*self._local_rays(origins, dirs)) * self.scale.to(origins)

    def _line_interval(self, origins, dirs):
        iv = _interval_of(self.field, *self._local_rays(origins, dirs))
        if iv is None:
            return None
        s = self.scale.to(origins)
        return iv[0] * s, iv[1] * s


class Scaled(Field):
    """``factor * child``: same zero set, deliberately not a distance (over/under-estimate)."""

    def __init__(self, field: Field, factor: _Num):
        super().__init__()
        self.field = field
        self.factor = _param(factor, (), "factor")

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.factor.to(points) * self.field(points)

    def intersect(self, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        return self.field.intersect(origins, dirs)

    def _line_interval(self, origins, dirs):
        # A negative factor swaps inside and outside, so the child's interval would lie.
        if not bool(self.factor > 0):
            return None
        return _interval_of(self.field, origins, dirs)


class Clamped(Field):
    """``clamp(child, -limit, limit)``, like DeepSDF's truncated training target."""

    def __init__(self, field: Field, limit: _Num = 0.1):
        super().__init__()
        self.field = field
        self.limit = _param(limit, (), "limit")

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        lim = self.limit.to(points)
        # minimum/maximum rather than clamp so the gradient also reaches ``limit``.
        return torch.minimum(torch.maximum(self.field(points), -lim), lim)

    def intersect(self, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        return self.field.intersect(origins, dirs)

    def _line_interval(self, origins, dirs):
        return _interval_of(self.field, origins, dirs)


class Constant(Field):
    """``f = value`` everywhere: positive is the empty shape, negative the full one."""

    def __init__(self, value: _Num = 1.0):
        super().__init__()
        self.value = _param(value, (), "value")

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        # The 0 * x term keeps the output on the points' graph, so normals computed with
        # autograd.grad(f, points) get zeros instead of an "unused input" error.
        return self.value.to(points) + 0.0 * points[:, 0]

    def intersect(self, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        if not bool(self.value > 0):
            raise NotImplementedError("Constant with value <= 0 has no well-defined first hit")
        return torch.full_like(origins[:, 0], _INF)


def chair(
    arms: bool = False,
    half_width: float = 0.3,
    half_depth: float = 0.3,
    seat_thickness: float = 0.06,
    leg_length: float = 0.59,
    leg_width: float = 0.06,
    back_height: float = 0.6,
    back_thickness: float = 0.06,
    arm_height: float = 0.22,
) -> Union:
    """A chair as a Union of Boxes in the y-up frame, facing +z (backrest at -z).

    The seat top is at y = 0; legs hang below it, the backrest rises above it. The default
    proportions span y in [-0.65, 0.6] and fit in a sphere of radius ~0.78 (arms included).
    Parts overlap instead of touching face to face: coincident faces would put f = 0 on
    interior planes, which sphere tracers and first-root searches can stop on.
    Children order: seat, 4 legs (front-left, front-right, back-left, back-right), back,
    then, with ``arms``, 2 armrests and 2 front arm posts.
    """
    st, lw, bt = seat_thickness, leg_width, back_thickness
    parts = [Box((half_width, st / 2, half_depth), (0.0, -st / 2, 0.0))]
    # Legs, back and arm posts reach half-way into the part they attach to.
    leg_top, leg_bottom = -st / 2, -st - leg_length
    leg_half_y = (leg_top - leg_bottom) / 2
    lx, lz = half_width - lw / 2, half_depth - lw / 2
    for z in (lz, -lz):
        for x in (-lx, lx):
            parts.append(Box((lw / 2, leg_half_y, lw / 2), (x, leg_bottom + leg_half_y, z)))
    back_half_y = (back_height + st / 2) / 2
    parts.append(Box((half_width, back_half_y, bt / 2),
                     (0.0, back_height - back_half_y, -(half_depth - bt / 2))))
    if arms:
        aw, ah = 0.06, 0.04
        ax = half_width - aw / 2
        z0 = -(half_depth - bt / 2)  # back's mid-plane
        for x in (-ax, ax):
            parts.append(Box((aw / 2, ah / 2, (half_depth - z0) / 2), (x, arm_height, (half_depth + z0) / 2)))
        post_half_y = (arm_height + st / 2) / 2
        for x in (-ax, ax):
            parts.append(Box((aw / 2, post_half_y, aw / 2), (x, arm_height - post_half_y, half_depth - aw / 2)))
    return Union(*parts)
