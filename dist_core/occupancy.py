"""Empty-space skipping: an occupancy grid of the bounding sphere, built from the field.

Most of a march's queries cross empty space: a ray that misses the object spends 15 steps
crossing the bounding sphere at the clamp's pace, and a ray that hits spends most of its
steps before it nears the surface. One query at the centre ``c`` of a cell of side ``h``
proves the whole cell empty when ``|f(c)| > L * sqrt(3) / 2 * h + threshold`` for a field
whose slope is at most ``L`` (``|f|`` is read no further than the step clamp, as the march
reads it, so cells can be proven empty only when ``L * sqrt(3) / 2 * h`` is below the clamp).
The march's own steps assume ``L = 1``: a step of ``f`` trusts the ball of radius ``f``.

The grid is built afresh for every trace (a code changes every optimisation step), over the
cubes that meet the bounding sphere, in the field's own (world) frame. A cell counts as empty
only when the ball its centre's value clears also covers every point within a quarter cell of
it; samples half a cell apart along a ray then prove the stretches between them empty, so each
ray marches only from a quarter cell before its first sample in a cell that may hold surface to
a quarter cell after its last, and a ray with none is a miss without a query. Cells that meet
the sphere's boundary with a negative value count as occupied, so that a ray entering the
sphere inside the object still hits the sphere there (the tracer's clipping rule).

Where the bound fails (a field steeper than ``L``), a ray can start past a surface. The
tracer re-marches from the sphere any ray whose first value after a skip is inside the
object (``tracer.trace``); a surface skipped entirely stays lost, as it would be by a
sphere-tracing step that trusts the same bound.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass
class Occupancy:
    """Cells of the cube ``lo + [0, n h]^3`` (world frame) that may hold surface."""

    lo: torch.Tensor  # [3] the cube's corner
    h: float  # cell side
    occ: torch.Tensor  # [n, n, n] bool: may hold surface
    value: torch.Tensor  # [n, n, n] clamped |f| at the cell centres; inf where not evaluated
    queries: int  # centres evaluated


def build(F, cfg, threshold: float, device=None) -> Occupancy:
    """The occupancy of the bounding sphere on a ``cfg.skip_cells``^3 grid of its cube.

    F: the field's marching copy, points [P, 3] -> [P] (a ``QueryCounter``: queries counted).
    cfg: the march's settings (a ``tracer.MarchConfig`` in the field's units: bounding sphere,
    step clamp, ``skip_cells``, ``skip_lipschitz``); threshold: its convergence threshold.
    """
    R, cells, clamp, lipschitz = float(cfg.bound_radius), cfg.skip_cells, cfg.clamp, cfg.skip_lipschitz
    c = torch.as_tensor(cfg.bound_center, dtype=torch.float32, device=device)
    h = 2 * R / cells
    lo = c - R
    ax = torch.arange(cells, dtype=torch.float32, device=device)
    ijk = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    centres = lo + (ijk + 0.5) * h
    half = math.sqrt(3) / 2 * h
    dist = (centres - c).norm(dim=-1)
    meets = dist <= R + half  # cells that meet the sphere
    value = torch.full((cells ** 3,), math.inf, device=device)
    f = F(centres[meets]).float()
    value[meets] = f.abs().clamp(max=clamp)
    # Not proven empty (NaN included: a comparison with NaN is False).
    occ = torch.zeros(cells ** 3, dtype=torch.bool, device=device)
    # Empty means the ball of radius half + h / 4 around the centre: it also clears every
    # point within h / 4 of the cell, which samples h / 2 apart along a ray need.
    occ[meets] = ~(value[meets] > lipschitz * (half + h / 4) + threshold)
    # Inside the object where it meets the sphere: the sphere itself is a surface there.
    occ[meets] |= (f < 0) & (dist[meets] + half >= R)
    return Occupancy(lo, h, occ.reshape(cells, cells, cells), value.reshape(cells, cells, cells), int(meets.sum()))


def intervals(g: Occupancy, o: torch.Tensor, d: torch.Tensor, t0: torch.Tensor, t1: torch.Tensor,
              chunk: int = 1 << 12):
    """Where rays ``o + t d`` ([N, 3], unit d) within [t0, t1] ([N]) may meet surface.

    Returns (t_start [N], t_end [N], empty [N] bool, t_low [N]): the stretch to march, whether
    the ray meets no cell that may hold surface, and the t of its sample in the cell of the
    smallest clamped |f| (an empty ray's stand-in for its closest approach).
    """
    n = g.occ.shape[0]
    dev, dt = o.device, o.dtype
    occ, value, lo = g.occ.to(dev), g.value.to(dev), g.lo.to(dev, dt)
    span = (t1 - t0).clamp_min(0)
    finite = torch.isfinite(span)
    step = g.h / 2
    K = int(math.ceil(float(span[finite].max()) / step)) + 1 if bool(finite.any()) else 1
    k = torch.arange(K + 1, device=dev, dtype=dt)
    outs = []
    for s in range(0, o.shape[0], chunk):
        sl = slice(s, s + chunk)
        a, b = t0[sl], torch.where(finite[sl], t1[sl], t0[sl])
        ts = torch.minimum(a[:, None] + k * step, b[:, None])  # [M, K + 1], the last at t1
        x = o[sl, None] + ts[..., None] * d[sl, None]
        idx = ((x - lo) / g.h).floor().long().clamp(0, n - 1)
        flat = (idx[..., 0] * n + idx[..., 1]) * n + idx[..., 2]
        inside = occ.reshape(-1)[flat]
        any_ = inside.any(1)
        first = inside.float().argmax(1)
        last = K - inside.flip(1).float().argmax(1)
        # A sample in an empty cell clears h / 4 either side of itself: the stretch up to a
        # quarter cell before the first sample in a cell that may hold surface is empty.
        t_start = torch.maximum(ts.gather(1, first[:, None])[:, 0] - step / 2, a)
        t_end = torch.minimum(ts.gather(1, last[:, None])[:, 0] + step / 2, b)
        low = value.reshape(-1)[flat].argmin(1)
        outs.append((t_start, t_end, ~any_, ts.gather(1, low[:, None])[:, 0]))
    return tuple(torch.cat(z) for z in zip(*outs))
