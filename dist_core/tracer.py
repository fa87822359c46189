"""Sphere tracing with every scheduling trick of DIST's feedforward table.

The march runs under ``no_grad`` on a (possibly bf16) marching copy of the field and only
finds where each ray stops; the renderer then restores gradients with one differentiable
step (see ``renderer.py``). Per-ray logic, shared by all schedules:

- start at the ray's entry into the bounding sphere (or at the camera when it is inside);
- step by ``alpha * clamp(|f|, clamp)`` (``alpha > 1`` = aggressive marching). An aggressive
  step is only guaranteed free of surface for its first ``1 / alpha``; if the value at the new
  point is too small to cover the unchecked rest (``f < (alpha - 1) * step``) the step is
  rejected and the ray goes back to the safe point, so thin parts are not tunnelled through;
- a sign change brackets the surface, which is then refined by regula falsi (Illinois): this
  converges for fields that over-estimate distance and after overshoots, where DIST's
  step-back oscillates;
- stop at ``|f| < threshold`` (hit) or past the bounding sphere (miss).

Schedules: ``naive`` loops over rays in Python (a reference and the ablation's first row);
otherwise all rays advance together, ``dynamic`` evaluates only rays still marching, and
coarse-to-fine marches at image scales (e.g. 4, 2, 1) and splits each ray into its 2x2 children.
Rays that are not coarse-to-fine (scattered pixels, plain schedules) can skip empty space:
``skip_cells`` builds an occupancy grid of the bounding sphere from the field (``occupancy``)
and each ray marches only the stretch where it meets cells that may hold surface.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Self

import torch

from . import occupancy
from .field import QueryCounter, marching
from .precision import bf16_supported
from .rays import ray_sphere

ACTIVE, HIT, MISS = 0, 1, 2


@dataclass
class MarchConfig:
    """What the no-grad march reads; ``renderer.TracerConfig`` adds the differentiable step."""

    max_steps: int = 50  # field evaluations per ray in the march, over all scales
    threshold: float = 5e-5  # convergence |f| < threshold
    bound_radius: float = 1.0  # bounding sphere (canonical unit sphere by default)
    bound_center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    naive: bool = False  # per-ray Python loop (tiny images only)
    dynamic: bool = True  # converged and escaped rays leave the batch
    aggressive: float = 1.0  # step ratio alpha; 1 = plain sphere tracing
    clamp: float = math.inf  # largest |f| used for a step (DeepSDF's clamp: 0.1)
    min_thickness: float = 1e-3  # thinnest part an aggressive step is guaranteed not to skip
    c2f_scales: tuple[int, ...] = ()  # e.g. (4, 2, 1): coarse-to-fine image scales
    c2f_steps: tuple[int, ...] = ()  # steps at every scale but the last, e.g. (3, 3)
    march_dtype: str = "float32"  # "float32", "bfloat16" or "auto" (bf16 where fast)
    coarse_threshold: float = 1e-3  # a bf16 march hands rays to float32 this close to a surface
    finish_steps: int = 25  # float32 steps after a bf16 march
    finish_secant: bool = False  # aim those steps past the root their last two samples predict
    # Aim the finest coarse-to-fine scale's steps the same way (frames only: scattered rays'
    # closest approaches, which the silhouette loss reads, would move).
    c2f_secant: bool = False
    chunk: int = 1 << 16  # points per field call in the march
    # Empty-space skipping (``occupancy``): cells per axis of a grid over the bounding sphere's
    # cube, built from the field each trace; 0: off. A cell is proven empty by one query under
    # the slope bound ``skip_lipschitz`` (the march's own steps assume 1).
    skip_cells: int = 0
    skip_lipschitz: float = 1.0

    @classmethod
    def preset(cls, name: str, **overrides) -> Self:
        """The schedule ``name`` with ``overrides``; the presets set march fields only, so a
        subclass's own fields (TracerConfig's step settings) keep their defaults."""
        if name not in _PRESETS:
            raise ValueError(f"unknown tracer preset {name!r}; known: {', '.join(_PRESETS)}")
        return cls(**{**asdict(_PRESETS[name]), **overrides})

    def to_dict(self) -> dict:
        return asdict(self)


_PAPER = dict(threshold=5e-5, bound_radius=1.0, clamp=0.1, max_steps=50)
_PRESETS: dict[str, MarchConfig] = {
    "naive": MarchConfig(naive=True, dynamic=False, **_PAPER),
    "parallel": MarchConfig(dynamic=False, **_PAPER),
    "dynamic": MarchConfig(dynamic=True, **_PAPER),
    "aggressive": MarchConfig(dynamic=True, aggressive=1.5, **_PAPER),
    "dist": MarchConfig(dynamic=True, aggressive=1.5, c2f_scales=(4, 2, 1), c2f_steps=(3, 3), **_PAPER),
    "dist100": MarchConfig(dynamic=True, aggressive=1.5, c2f_scales=(4, 2, 1), c2f_steps=(3, 3), **{**_PAPER, "max_steps": 100}),
    # Ours: coarse-to-fine from 16x (most rays' far steps are shared by 256 pixels), bf16
    # march where the CPU has it, float32 finish; chosen on the fitted chair decoder at 128 and
    # 256 px against (8, 4, 2, 1) and (32, ..., 1) schedules (README, "fast preset").
    # 75 steps, not the paper's 50: on the demo's optimisation rays (float32 march, 8,192
    # pixels) 50 left 46 grazing rays unfinished, counted as misses on the silhouette where
    # the loss acts (3,253 hits against the converged reference's 3,275); 75 found all 3,275
    # for 0.6% more queries.
    # The finest scale's steps are secant-aimed (``c2f_secant``), with 4 steps at every coarser
    # scale (was (4, 3, 3, 2), plain): on the fitted 8x512 chair decoder at 512 px 447,770 ->
    # 293,183 march queries (1.71 -> 1.12 a pixel), IoU 0.99960 -> 0.99954 and p99 depth error
    # 2.1e-4 -> 1.3e-4 against the converged reference (``dist``: 2.0e-4); at 128 px 46,618 ->
    # 28,226 (before the doubled steps back in ``_step``; with them, ``dist-bench renderer``
    # at 512 px: 298,771). Extra coarse steps pay once the children close in fast: plain
    # children spent 5.4 queries each at full resolution, many crawling along oblique faces.
    "fast": MarchConfig(
        dynamic=True, aggressive=1.5, c2f_scales=(16, 8, 4, 2, 1), c2f_steps=(4, 4, 4, 4), c2f_secant=True,
        march_dtype="auto", **{**_PAPER, "max_steps": 75},
    ),
    # fast with a secant-aimed float32 finish after a bf16 march (``_polish``) and the paper's
    # 50 steps: fewer queries where bf16 runs, but the demo reconstruction (then rendered as
    # whole frames, on an AMX CPU) ended at Chamfer x1000 0.960 with it against 0.933, so it
    # is not the default. Without bf16 it differs from fast only in its 50 steps.
    "fast-secant": MarchConfig(
        dynamic=True, aggressive=1.5, c2f_scales=(16, 8, 4, 2, 1), c2f_steps=(4, 4, 4, 4), c2f_secant=True,
        march_dtype="auto", finish_secant=True, **_PAPER,
    ),
    # Converged reference for accuracy measurements: plain steps, tight threshold.
    "reference": MarchConfig(dynamic=True, aggressive=1.0, max_steps=1000, threshold=1e-6, bound_radius=1.0, clamp=0.1),
}


@dataclass
class TraceResult:
    """Where each ray stopped. All [N] unless noted; t is distance along the unit ray."""

    t: torch.Tensor
    hit: torch.Tensor  # bool
    t_min: torch.Tensor  # t of the smallest |f| seen (silhouette)
    abs_min: torch.Tensor  # that smallest |f|
    f_min: torch.Tensor  # that f, signed
    own_min: torch.Tensor  # bool: sampled on this ray (not a coarse-to-fine parent's stand-in)
    buf_t: torch.Tensor | None  # [N, K] t of the K samples with smallest |f| (dist gradient)
    buf_f: torch.Tensor | None  # [N, K] their |f|; inf marks unused slots
    queries: int
    steps: int
    unskipped: int = 0  # rays marched again without the occupancy grid (its bound failed)


def resolve_march_dtype(cfg: MarchConfig, device: torch.device) -> torch.dtype:
    if cfg.march_dtype == "float32":
        return torch.float32
    if cfg.march_dtype == "bfloat16":
        return torch.bfloat16
    if cfg.march_dtype == "auto":
        return torch.bfloat16 if bf16_supported(device) else torch.float32
    raise ValueError(f"march_dtype must be float32, bfloat16 or auto, got {cfg.march_dtype!r}")


class _Rays:
    """Flat per-ray marching state (every tensor [N] unless noted)."""

    def __init__(self, o, d, t_start, t_far, clip_start, K, like=None):
        N = o.shape[0]
        dev = o.device
        f32 = dict(dtype=o.dtype, device=dev)
        self.o, self.d = o, d
        self.t = t_start.clone()
        self.t_entry = t_start.clone()  # where the ray enters the bounding sphere (or 0)
        self.t_far = t_far
        self.status = torch.full((N,), ACTIVE, dtype=torch.int8, device=dev)
        self.s0 = torch.ones(N, **f32)  # side of the surface the march started on
        self.first = torch.ones(N, dtype=torch.bool, device=dev)  # root ray, not yet evaluated
        self.clip_start = clip_start  # starts on the bounding sphere (camera outside it)
        self.has_lo = torch.zeros(N, dtype=torch.bool, device=dev)
        self.t_lo = torch.zeros(N, **f32)
        self.f_lo = torch.zeros(N, **f32)
        self.bracket = torch.zeros(N, dtype=torch.bool, device=dev)
        self.t_hi = torch.zeros(N, **f32)
        self.f_hi = torch.zeros(N, **f32)
        self.side = torch.zeros(N, dtype=torch.int8, device=dev)  # Illinois: last end replaced
        self.safe = torch.zeros(N, **f32)  # guaranteed-free part of the last step
        self.gap = torch.zeros(N, **f32)  # the rest of the last step, not yet proven free
        self.pending = torch.zeros(N, dtype=torch.bool, device=dev)  # last step was aggressive
        self.back = torch.zeros(N, **f32)  # length of the last step back out of the object (0: none)
        # How fast s0 * f falls along the ray between its last two samples (0: not known); a
        # coarse-to-fine child inherits its parent's, so a secant step needs one sample, not two.
        self.slope = torch.zeros(N, **f32)
        self.t_min = t_start.clone()
        self.abs_min = torch.full((N,), math.inf, **f32)
        self.f_min = torch.zeros(N, **f32)
        self.own_min = torch.zeros(N, dtype=torch.bool, device=dev)
        self.skipped = torch.zeros(N, dtype=torch.bool, device=dev)  # starts past its entry by the grid
        # Coarse-to-fine: the child rays of this ray are free of surface up to t_cs (see
        # _step); lat is their angular offset from this ray, None at the finest scale.
        self.t_cs = t_start.clone()
        self.lat = None
        self.K = K
        self.buf_t = torch.zeros(N, K, **f32) if K else None
        self.buf_f = torch.full((N, K), math.inf, **f32) if K else None

    FIELDS = ("o", "d", "t", "t_entry", "t_far", "status", "s0", "first", "clip_start", "has_lo", "t_lo", "f_lo",
              "bracket", "t_hi", "f_hi", "side", "safe", "gap", "pending", "back", "slope", "t_min", "abs_min", "f_min", "own_min", "skipped", "buf_t", "buf_f",
              "t_cs", "lat")

    def put(self, idx, sub: "_Rays") -> None:
        """Write the marching state of ``sub`` (rays ``idx`` of this one, marched apart) back."""
        for k in self.FIELDS:
            v = getattr(sub, k)
            if v is not None and k not in ("o", "d", "lat"):
                getattr(self, k)[idx] = v

    def take(self, idx):
        new = object.__new__(_Rays)
        for k in self.FIELDS:
            v = getattr(self, k)
            setattr(new, k, None if v is None else v[idx])
        new.K = self.K
        return new


def _step(S: _Rays, idx: torch.Tensor, f: torch.Tensor, cfg: MarchConfig, threshold: float,
          secant: bool = False) -> None:
    """Advance rays ``idx`` of S given f at their current points (in place).

    secant: over-relax a step toward the root the last two accepted samples predict (see
    ``_polish``), still under the rejection rule.
    """
    t = S.t[idx]
    s0 = S.s0[idx]
    first = S.first[idx]
    # The first value of a root ray fixes the side it marches on; a ray entering the bounding
    # sphere inside the object hits the sphere itself (the sphere closes clipped shapes).
    t_entry = S.t_entry[idx]
    clip_hit = S.clip_start[idx] & (t <= t_entry) & (f < 0)
    s0 = torch.where(first, torch.where(f < 0, -torch.ones_like(f), torch.ones_like(f)), s0)
    s0 = torch.where(clip_hit, torch.ones_like(s0), s0)
    S.s0[idx] = s0
    S.first[idx] = False
    sf = s0 * f
    af = f.abs()

    better = af < S.abs_min[idx]
    S.abs_min[idx] = torch.where(better, af, S.abs_min[idx])
    S.t_min[idx] = torch.where(better, t, S.t_min[idx])
    S.f_min[idx] = torch.where(better, f, S.f_min[idx])
    S.own_min[idx] = S.own_min[idx] | better
    if S.K:
        bt, bf = S.buf_t[idx], S.buf_f[idx]
        worst, wi = bf.max(-1)
        ins = af < worst
        rows = ins.nonzero()[:, 0]
        bt[rows, wi[rows]] = t[rows]
        bf[rows, wi[rows]] = af[rows]
        S.buf_t[idx], S.buf_f[idx] = bt, bf

    if S.lat is not None:
        # A sample's free ball of radius |f| also clears a chord of each child ray, which runs
        # at lateral distance lat * t. Extending the children's free stretch only while the
        # chords overlap keeps it a guarantee: children start there and cannot tunnel.
        # The radius is clamped like a step: fields that over-estimate distance would
        # otherwise clear the children straight through the object.
        cs = S.t_cs[idx]
        delta = S.lat[idx] * t
        rad = af.clamp(max=cfg.clamp)
        half = (rad * rad - delta * delta).clamp_min(0).sqrt()
        grow = (sf > 0) & (rad > delta) & (t - half <= cs)
        S.t_cs[idx] = torch.where(grow, torch.maximum(cs, t + half), cs)

    has_lo, bracket, pending = S.has_lo[idx], S.bracket[idx], S.pending[idx]
    t_lo, f_lo, t_hi, f_hi = S.t_lo[idx], S.f_lo[idx], S.t_hi[idx], S.f_hi[idx]
    side, safe, gap = S.side[idx], S.safe[idx], S.gap[idx]

    alpha = cfg.aggressive
    # Guard of aggressive marching: the new point's ball must cover the unchecked stretch.
    # A point that fails it is not trusted even when |f| is small (it may lie behind a thin
    # part, or inside it near the far face) unless the unchecked gap is thinner than
    # ``min_thickness`` (rejecting every such point cost 4% more queries on a sphere).
    unsafe = pending & ~bracket & (sf < gap)
    gap_open = unsafe & (gap - af >= cfg.min_thickness)
    conv = ((af < threshold) & ~gap_open) | clip_hit
    crossed = ~conv & (sf < 0)
    same = ~conv & ~crossed
    reject = same & unsafe
    new_t = torch.where(reject, t_lo + safe, t)
    new_pending = pending & ~reject

    # New bracket or an updated end (Illinois halves the stale end's value to keep converging).
    into = crossed & (has_lo | bracket)
    up_hi = into
    up_lo = same & bracket
    f_lo = torch.where(up_hi & (side == 1), f_lo * 0.5, f_lo)
    f_hi = torch.where(up_lo & (side == -1), f_hi * 0.5, f_hi)
    t_hi = torch.where(up_hi, t, t_hi)
    f_hi = torch.where(up_hi, sf, f_hi)
    t_lo = torch.where(up_lo, t, t_lo)
    f_lo = torch.where(up_lo, sf, f_lo)
    side = torch.where(up_hi, torch.ones_like(side), torch.where(up_lo, -torch.ones_like(side), side))
    bracket = bracket | into
    denom = f_lo - f_hi
    sec = t_lo + f_lo * (t_hi - t_lo) / torch.where(denom > 0, denom, torch.ones_like(denom))
    new_t = torch.where(bracket & (up_hi | up_lo), sec, new_t)
    narrow = bracket & ((t_hi - t_lo) < 1e-7)

    # A crossing with no point behind it (a coarse-to-fine child started inside, just past a
    # surface its parent's free stretch nearly reached): step back, doubling the step each
    # time. Steps of |f| alone never get out at grazing incidence (|f| shrinks by the sine
    # each step: 59 steps left a ray inside a box face 6e-4 deep); the stretch behind the
    # start is free, so a long step back lands outside and the march goes on from there.
    back = crossed & ~has_lo & ~bracket
    if back.any():  # children only; a ray once outside gains has_lo and never steps back again
        back_len = torch.maximum(-sf, 2 * S.back[idx])
        new_t = torch.where(back, torch.maximum(t - back_len, t_entry), new_t)
        S.back[idx] = torch.where(back, back_len, torch.zeros_like(back_len))

    # Ordinary (or aggressive) step from an accepted point.
    adv = same & ~reject & ~bracket
    step = sf.clamp(max=cfg.clamp)
    reach = alpha * step
    if secant or S.lat is not None:  # read by aimed steps and handed to children only
        slope = torch.where(has_lo & (t > t_lo), (f_lo - sf) / (t - t_lo).clamp_min(1e-12), S.slope[idx])
        S.slope[idx] = slope
    if secant:
        # Two samples on a falling field (or one and the parent's slope) predict the root at
        # sf / slope: aim past it (x1.5), so that the step usually brackets the surface and
        # regula falsi ends it, instead of being rejected just short of it. Capped like the
        # longest aggressive step.
        aim = torch.where(slope > 0, 1.5 * sf / slope.clamp_min(1e-12), reach)
        reach = torch.maximum(reach, aim.clamp(max=alpha * cfg.clamp))
    t_lo = torch.where(adv, t, t_lo)
    f_lo = torch.where(adv, sf, f_lo)
    has_lo = has_lo | adv
    t_far = S.t_far[idx]
    escaped = adv & (t + step > t_far)
    nt = torch.minimum(t + reach, t_far)
    new_t = torch.where(adv, nt, new_t)
    new_pending = torch.where(adv, (reach > step) if secant else torch.full_like(new_pending, alpha > 1), new_pending)
    safe = torch.where(adv, step, safe)
    gap = torch.where(adv, (alpha - 1) * step if not secant else reach - step, gap)

    # A step too small to move t in this precision (far cameras in float32) has converged.
    conv = conv | (adv & (nt == t) & ~escaped)
    status = S.status[idx]
    status = torch.where(conv | narrow, torch.full_like(status, HIT), status)
    status = torch.where(escaped & ~conv, torch.full_like(status, MISS), status)
    new_t = torch.where(conv, t, new_t)
    new_t = torch.where(narrow & ~conv, sec, new_t)

    S.t[idx] = new_t
    S.status[idx] = status
    S.has_lo[idx], S.bracket[idx], S.pending[idx] = has_lo, bracket, new_pending
    S.t_lo[idx], S.f_lo[idx], S.t_hi[idx], S.f_hi[idx] = t_lo, f_lo, t_hi, f_hi
    S.side[idx], S.safe[idx], S.gap[idx] = side, safe, gap


def _march(S: _Rays, F: QueryCounter, cfg: MarchConfig, steps: int, threshold: float, dynamic: bool,
           secant: bool = False) -> int:
    """Run ``steps`` evaluations over the rays of S; returns the steps taken."""
    # Rays that never entered the bounding sphere are not marched by any schedule.
    live = (S.status != MISS).nonzero()[:, 0]
    taken = 0
    for _ in range(steps):
        act = (S.status == ACTIVE).nonzero()[:, 0]
        if dynamic and act.numel() == 0:
            break
        if dynamic:
            x = S.o[act] + S.t[act, None] * S.d[act]
            f = F(x)
        else:
            # Parallel without dynamic batching evaluates every ray every step, as in DIST's table.
            f_live = F(S.o[live] + S.t[live, None] * S.d[live])
            f = torch.empty_like(S.t)
            f[live] = f_live
            f = f[act]
        _step(S, act, f, cfg, threshold, secant)
        taken += 1
    return taken


def _finish_state(S: _Rays):
    """Unfinished bracketed rays take the secant estimate and count as hits."""
    # t already holds the last secant estimate.
    S.status[(S.status == ACTIVE) & S.bracket] = HIT
    return S


def _grid_children(ij: torch.Tensor, Hs: int, Ws: int, ratio: int):
    """Children of pixels ``ij`` [M, 2] one scale finer: parent index [M'] and child ij [M', 2]."""
    offs = torch.stack(torch.meshgrid(torch.arange(ratio), torch.arange(ratio), indexing="ij"), -1).reshape(-1, 2).to(ij.device)
    child = (ij[:, None, :] * ratio + offs[None]).reshape(-1, 2)
    parent = torch.arange(ij.shape[0], device=ij.device).repeat_interleave(offs.shape[0])
    ok = (child[:, 0] < Hs) & (child[:, 1] < Ws)
    return parent[ok], child[ok]


def _block_centres(ij: torch.Tensor, scale: int, H: int, W: int) -> torch.Tensor:
    """Pixel-coordinate centres (u, v) of the full-resolution blocks of pixels ``ij`` at ``scale``."""
    i0, j0 = ij[:, 0] * scale, ij[:, 1] * scale
    i1, j1 = (i0 + scale).clamp(max=H), (j0 + scale).clamp(max=W)
    return torch.stack([(j0 + j1) / 2.0, (i0 + i1) / 2.0], -1)


def trace(field, cams, cfg: MarchConfig, uv: torch.Tensor | None = None, buffer: int = 0) -> TraceResult:
    """March the rays of ``cams`` (every pixel, or pixel coordinates ``uv`` [B, N, 2]) without grad.

    buffer: how many samples with the smallest |f| each ray keeps (``buf_t`` / ``buf_f``,
    the samples DIST's gradient re-queries); 0 keeps none.
    Returns a TraceResult over the B*N rays, row-major pixels view by view.
    """
    cams.validate()
    mdtype = resolve_march_dtype(cfg, cams.R.device)
    with torch.no_grad():
        F = QueryCounter(marching(field, mdtype), cfg.chunk)
        thr = _march_threshold(cfg, mdtype)
        grid = None
        if uv is None and len(cfg.c2f_scales) > 1 and not cfg.naive:
            # Not skipped: the coarse rays share the far steps already (skipping them cost a
            # 512 px frame 32% more queries: the children lose their parents' free stretch).
            S, steps = _trace_c2f(F, cams, cfg, buffer, mdtype)
        else:
            if cfg.skip_cells and not cfg.naive:
                grid = occupancy.build(F, cfg, thr, cams.R.device)
            if uv is None:
                uv = cams.pixel_grid().reshape(1, -1, 2).expand(cams.B, -1, -1)
            o, d, _ = (a.detach() for a in cams.rays(uv))
            o, d = o.reshape(-1, 3), d.reshape(-1, 3)
            if cfg.naive:
                return _trace_naive(F, o, d, cfg, buffer)
            S = _root_rays(o, d, cfg, buffer)
            _skip(S, grid)
            steps = _march(S, F, cfg, cfg.max_steps, thr, cfg.dynamic)
        unskipped = _unskip(S, F, cfg, thr) if grid is not None else 0
        if mdtype != torch.float32:
            steps += _polish(S, field, F, cfg)
        _finish_state(S)
        return TraceResult(S.t, S.status == HIT, S.t_min, S.abs_min, S.f_min, S.own_min, S.buf_t, S.buf_f, F.n, steps,
                           unskipped)


def _skip(S: _Rays, grid) -> None:
    """Move the active rays of S to the stretch the occupancy grid leaves them (in place):
    start before their first cell that may hold surface, escape after their last; a ray
    with none is a miss, its closest approach stood in by the sample of smallest |f|."""
    if grid is None:
        return
    a = (S.status == ACTIVE).nonzero()[:, 0]
    if a.numel() == 0:
        return
    t = S.t[a]
    ts, te, empty, low = occupancy.intervals(grid, S.o[a], S.d[a], t, S.t_far[a])
    S.skipped[a] = (ts > t) & ~empty
    S.t[a] = torch.where(empty, t, ts)
    S.t_far[a] = torch.where(empty, S.t_far[a], te)
    gone = a[empty]
    S.status[gone] = MISS
    S.t_min[gone] = low[empty]


def _unskip(S: _Rays, F: QueryCounter, cfg: MarchConfig, threshold: float) -> int:
    """March again, from the bounding sphere and without the grid, every ray whose first
    value after a skip was inside the object: the grid's slope bound failed there, or the
    camera is inside the object (then the march from inside finds the same exit).
    Returns how many rays that was."""
    bad = (S.skipped & (S.s0 < 0)).nonzero()[:, 0]
    if bad.numel() == 0:
        return 0
    R = _root_rays(S.o[bad], S.d[bad], cfg, S.K)
    _march(R, F, cfg, cfg.max_steps, threshold, True)
    S.put(bad, R)
    return int(bad.numel())


def _march_threshold(cfg: MarchConfig, mdtype) -> float:
    # A bf16 field is only accurate to ~1e-4, so it marches to a looser threshold and
    # float32 steps finish the job (``_polish``).
    return cfg.threshold if mdtype == torch.float32 else max(cfg.threshold, cfg.coarse_threshold)


def _polish(S: _Rays, field, F: QueryCounter, cfg: MarchConfig) -> int:
    """Finish a low-precision march in float32.

    The bf16 march only brings rays to within ``coarse_threshold`` of a surface; the float32
    field then marches those rays on, with the full rules, to ``cfg.threshold``; with
    ``finish_secant`` its steps are over-relaxed toward the root its last two samples predict
    (``_step``'s ``secant``): on the
    fitted 8x512 decoder at 256 px that cut the float32 queries from 35,080 to 24,273 and the
    p99 depth error from 1.9e-6 to 8.3e-7 (IoU 0.99951 to 0.99976); plain aggressive steps
    were rejected every other step at oblique incidence, a linear crawl. Rays it
    cannot converge (bf16 near misses) end as misses. A looser hand-over (2e-2) lost 3% of
    the silhouette on the fitted chair decoder at 128 px: grazing rays then need more float32
    steps than the finish allows.
    """
    hits = (S.status == HIT) | ((S.status == ACTIVE) & S.bracket)
    idx = hits.nonzero()[:, 0]
    if idx.numel() == 0 or cfg.finish_steps <= 0:
        return 0
    sub = S.take(idx)
    sub.status[:] = ACTIVE
    sub.lat = None
    F32 = QueryCounter(marching(field, torch.float32), cfg.chunk)
    steps = _march(sub, F32, cfg, cfg.finish_steps, cfg.threshold, True, secant=cfg.finish_secant)
    F.n += F32.n
    S.put(idx, sub)
    return steps


def _root_rays(o, d, cfg: MarchConfig, K: int) -> _Rays:
    t_near, t_far, ok = ray_sphere(o, d, cfg.bound_radius, cfg.bound_center)
    inside = ok & (t_near < 0)
    t_start = torch.where(ok, t_near.clamp_min(0), torch.zeros_like(t_near))
    S = _Rays(o, d, t_start, torch.where(ok, t_far, torch.zeros_like(t_far)), ok & ~inside, K)
    S.status[~ok] = MISS
    S.t_min = torch.where(ok, t_start, (-(o * d).sum(-1)).clamp_min(0))
    return S


def _trace_c2f(F: QueryCounter, cams, cfg: MarchConfig, K: int, mdtype):
    """Coarse-to-fine: march blocks of ``scale`` pixels, then split each ray into its children."""
    H, W = cams.size
    scales = list(cfg.c2f_scales)
    if scales[-1] != 1 or any(a % b for a, b in zip(scales, scales[1:])):
        raise ValueError(f"c2f_scales must end at 1 and each divide the previous: {scales}")
    budget = list(cfg.c2f_steps) + [cfg.max_steps - sum(cfg.c2f_steps)]
    thr = _march_threshold(cfg, mdtype)
    B = cams.B
    s = scales[0]
    Hs, Ws = -(-H // s), -(-W // s)
    ij = torch.stack(torch.meshgrid(torch.arange(Hs), torch.arange(Ws), indexing="ij"), -1).reshape(-1, 2).to(cams.R.device)
    b_idx = torch.arange(B, device=ij.device).repeat_interleave(ij.shape[0])
    ij = ij.repeat(B, 1)

    def rays_for(b_idx, ij, scale):
        uv = _block_centres(ij, scale, H, W).to(cams.K.dtype)
        out_o, out_d = torch.empty(uv.shape[0], 3, dtype=uv.dtype, device=uv.device), torch.empty(uv.shape[0], 3, dtype=uv.dtype, device=uv.device)
        for b in range(B):
            m = b_idx == b
            if m.any():
                ob, db, _ = cams[b].rays(uv[m][None])
                out_o[m], out_d[m] = ob[0].detach(), db[0].detach()
        return out_o, out_d

    def lateral(b_idx, scale, nxt):
        # Angular distance between a ray and its children one scale finer: the block centres
        # are (scale - nxt) / 2 pixels apart along each axis.
        px = (scale - nxt) / 2 * math.sqrt(2)
        f = torch.minimum(cams.K[b_idx, 0].abs(), cams.K[b_idx, 1].abs()).detach().to(o.dtype)
        return (px / f) * 1.01

    o, d = rays_for(b_idx, ij, s)
    S = _root_rays(o, d, cfg, K)
    S.lat = lateral(b_idx, s, scales[1])
    steps = 0
    for level, scale in enumerate(scales):
        finest = level == len(scales) - 1
        steps += _march(S, F, cfg, budget[level], thr, cfg.dynamic, secant=cfg.c2f_secant and finest)
        if finest:
            break
        nxt = scales[level + 1]
        Hn, Wn = -(-H // nxt), -(-W // nxt)
        parent, ij = _grid_children(ij, Hn, Wn, scale // nxt)
        b_idx = b_idx[parent]
        o, d = rays_for(b_idx, ij, nxt)
        t0n, t1n, okn = ray_sphere(o, d, cfg.bound_radius, cfg.bound_center)
        entry = torch.where(okn, t0n.clamp_min(0), torch.zeros_like(t0n))
        t_cs = S.t_cs[parent]
        # Children resume where their parent proved them free; where it proved nothing (it
        # never entered the sphere, or stalled before the child's entry) they start afresh.
        root = S.first[parent] | (t_cs <= entry)
        t_start = torch.where(root, entry, t_cs)
        C = _Rays(o, d, t_start, torch.where(okn, t1n, torch.zeros_like(t1n)), okn & (t0n > 0), K)
        C.t_entry = entry
        C.first = root
        C.s0 = torch.where(root, torch.ones_like(t_start), S.s0[parent])
        C.status[~okn | (t_start >= C.t_far)] = MISS
        # The parent's smallest-|f| point stands in for the child's until the child sees a
        # smaller one: the stretch the parent cleared may hold the child's closest approach.
        C.t_min = torch.where(okn & ~root, S.t_min[parent], torch.where(okn, t_start, (-(o * d).sum(-1)).clamp_min(0)))
        C.abs_min = torch.where(okn & ~root, S.abs_min[parent], C.abs_min)
        C.f_min = torch.where(okn & ~root, S.f_min[parent], C.f_min)
        C.slope = torch.where(root, C.slope, S.slope[parent])  # nearly parallel rays: a secant's first aim
        if level + 2 < len(scales):
            C.lat = lateral(b_idx, nxt, scales[level + 2])
        S = C
    # Reorder to row-major full-resolution pixels, view by view.
    order = (b_idx * H + ij[:, 0]) * W + ij[:, 1]
    inv = torch.empty_like(order)
    inv[order] = torch.arange(order.numel(), device=order.device)
    return S.take(inv), steps


def _trace_naive(F: QueryCounter, o, d, cfg: MarchConfig, K: int) -> TraceResult:
    """Scalar per-ray sphere tracing: the same rules as ``_step``, written plainly.

    It is the reference the batched schedules are tested against, and the table's first row.
    """
    N = o.shape[0]
    t_near, t_far, ok = ray_sphere(o, d, cfg.bound_radius, cfg.bound_center)
    T = torch.zeros(N, dtype=o.dtype)
    hit = torch.zeros(N, dtype=torch.bool)
    T_min = (-(o * d).sum(-1)).clamp_min(0)
    A_min = torch.full((N,), math.inf, dtype=o.dtype)
    F_min = torch.zeros(N, dtype=o.dtype)
    buf = torch.zeros(N, K, dtype=o.dtype) if K else None
    buf_f = torch.full((N, K), math.inf, dtype=o.dtype) if K else None
    alpha, thr = cfg.aggressive, cfg.threshold
    for r in range(N):
        if not bool(ok[r]):
            continue
        o_r, d_r, tf = o[r : r + 1], d[r : r + 1], float(t_far[r])
        clip = float(t_near[r]) > 0
        t = max(float(t_near[r]), 0.0)
        T_min[r] = t
        s0, lo, hi, last, pending, safe = None, None, None, 0, False, 0.0
        samples = []
        for _ in range(cfg.max_steps):
            f = float(F(o_r + t * d_r)[0])
            samples.append((abs(f), t))
            if abs(f) < A_min[r]:
                A_min[r], T_min[r], F_min[r] = abs(f), t, f
            if s0 is None:
                if clip and f < 0:
                    hit[r], T[r] = True, t
                    break
                s0 = -1.0 if f < 0 else 1.0
            sf = s0 * f
            unsafe = pending and hi is None and sf < (alpha - 1) * safe
            if abs(f) < thr and not (unsafe and (alpha - 1) * safe - abs(f) >= cfg.min_thickness):
                hit[r], T[r] = True, t
                break
            if sf < 0:
                if lo is None and hi is None:
                    t = max(t + sf, 0.0)
                    continue
                if last == 1:
                    lo = (lo[0], lo[1] * 0.5)
                hi, last = (t, sf), 1
            elif hi is not None:
                if last == -1:
                    hi = (hi[0], hi[1] * 0.5)
                lo, last = (t, sf), -1
            elif unsafe:
                t, pending = lo[0] + safe, False
                continue
            else:
                step = min(sf, cfg.clamp)
                lo = (t, sf)
                if t + step > tf:
                    break
                t, pending, safe = min(t + alpha * step, tf), alpha > 1, step
                continue
            t = lo[0] + lo[1] * (hi[0] - lo[0]) / (lo[1] - hi[1])
            if hi[0] - lo[0] < 1e-7:
                hit[r], T[r] = True, t
                break
        else:
            if hi is not None:
                hit[r], T[r] = True, t
        if K:
            best = sorted(samples)[:K]
            for k, (fs, ts) in enumerate(best):
                buf[r, k], buf_f[r, k] = ts, fs
    return TraceResult(T, hit, T_min, A_min, F_min, torch.isfinite(A_min), buf, buf_f, F.n, cfg.max_steps)
