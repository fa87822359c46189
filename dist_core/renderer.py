"""Differentiable depth, normals and silhouette from a sphere-traced field.

``render(field, cams, cfg)`` marches without a graph (``tracer.trace``), then restores
gradients with one differentiable step at each ray's stopping point:

- ``implicit``: the exact first-order surface-point derivative (IDR),
  ``t = t0 - (f(x0) - f(x0).detach()) / (grad f(x0) . v)``; x0 = o + t0 v carries the camera
  gradient, and the denominator is clipped away from zero (sign kept) at grazing angles;
- ``dist``: DIST's practical gradient, ``t = t0 + ratio * sum_k (f(x_k) - f(x_k).detach())``
  over the K marched samples with the smallest |f|; no 1 / (grad f . v) factor, so the
  direction is right but the magnitude is not the exact derivative.

The silhouette value is f at the point of smallest |f| along the ray (DIST): a hit ray's
point is its surface point; a ray that never entered the bounding sphere uses the sphere
point nearest to it plus its distance from the sphere, so the value stays finite and still
pulls the ray toward the object. Hits on pixels marked ``background`` take the deepest f
along the ray instead (the smallest of ``interior_samples`` samples from the hit to the
bounding sphere's exit, differentiated at that sample): the ray misses exactly when that value
rises above 0, as a missed ray hits exactly when its smallest f falls to 0, so both halves of
the silhouette loss have the gradient of the event they score. f at the surface point would
move the visible surface along its normal, which inside the rendered silhouette does not
remove the hit: on a plane seen from above, the false hits on the wings' tops pushed the
whole shape down, away from the masks (translation gradient of the wrong sign, measured).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field as dc_field

import torch

from .camera import Camera
from .field import QueryCounter, marching
from .rays import ray_sphere
from .tracer import MarchConfig, resolve_march_dtype, trace


@dataclass
class StepConfig:
    """The differentiable step at each ray's stopping point: gradient, refinement, silhouette."""

    gradient: str = "dist"  # "dist" (DIST's practical gradient) or "implicit" (exact)
    dist_buffer: int = 5  # samples with smallest |f| re-queried by the dist gradient
    dist_ratio: float = 1.5  # DIST's factor on the re-queried residuals
    grad_guard: float = 1e-3  # least |grad f . v| in the implicit gradient (grazing rays)
    refine: bool = True  # final Newton step along the ray at each hit (no extra queries)
    refine_guard: float = 0.02  # least |grad f . v| in that step: bounds it at grazing rays
    refine_max: float = 1e-3  # only hits with |f| below this are refined
    interior_samples: int = 32  # samples along a background hit's ray for its deepest f (silhouette)


# Bases in this order because dataclass fields follow the reverse MRO: the march fields come
# first, the order to_dict and recorded settings list them in.
@dataclass
class TracerConfig(StepConfig, MarchConfig):
    """Everything ``render`` reads: the march (MarchConfig) and the step (StepConfig), flat.

    ``TracerConfig.preset(name, **overrides)`` takes the march schedules of
    ``tracer.MarchConfig.preset`` (naive, parallel, dynamic, aggressive, dist, dist100, fast,
    reference).
    """


@dataclass
class RenderStats:
    queries: int  # every point the field evaluated (march + differentiable step)
    march_queries: int  # points evaluated by the march alone (DIST's #query)
    steps: int  # march iterations
    seconds: float  # wall time of the whole render
    hits: int
    # Where the render's work went: part -> (queries, seconds). march: the no-grad trace;
    # surface: the differentiable step at the hits (normals, refinement, gradient); misses:
    # the silhouette values of rays that hit nothing; interior: the deepest-f samples of
    # background hits. The graph's backward pass is not in here (it runs after render).
    parts: dict = dc_field(default_factory=dict)


@dataclass
class RenderOutput:
    """Images [B, H, W, ...] (or [B, N, ...] when rendered at pixel coordinates ``uv``)."""

    depth: torch.Tensor  # z-depth in the camera frame; 0 where nothing was hit
    hit: torch.Tensor  # bool
    normal: torch.Tensor  # [..., 3] world-frame unit normals; 0 where nothing was hit
    min_abs_sdf: torch.Tensor  # smallest |f| along each ray (a hit's surface value)
    min_sdf: torch.Tensor  # signed f there; a ``background`` hit: the deepest f (silhouette)
    points: torch.Tensor  # [..., 3] world surface points (differentiable); 0 where missed
    dist: torch.Tensor  # distance along the ray; 0 where missed
    stats: RenderStats


def safe_normalize(v: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """v / |v| with a bounded derivative where |v| = 0 (a field's gradient can vanish)."""
    return v / torch.sqrt((v * v).sum(-1, keepdim=True) + eps * eps)


def _guard(gv: torch.Tensor, eps: float) -> torch.Tensor:
    # Sign-preserving clip: a front-facing hit has grad f . v < 0; a zero counts as front.
    return torch.where(gv > 0, gv.clamp_min(eps), -(gv.abs().clamp_min(eps)))


def render(field, cams: Camera, cfg: TracerConfig | None = None, uv: torch.Tensor | None = None,
           silhouette: bool = True, normals: bool = True, background: torch.Tensor | None = None) -> RenderOutput:
    """Render ``field`` (world frame) seen by ``cams``.

    uv: optional pixel coordinates [B, N, 2] to render instead of the whole image (sparse
    depth, photometric warps); coarse-to-fine needs a full image and is skipped then.
    silhouette / normals: skip those outputs' extra field queries when they are not needed.
    background: optional bool [B, H, W] (or [B, N] with ``uv``), the pixels that should show
    no object: their hits get the deepest f along the ray as ``min_sdf`` (module docstring).
    """
    start = time.perf_counter()
    cfg = cfg or TracerConfig.preset("dist")
    if cfg.gradient not in ("dist", "implicit"):
        raise ValueError(f"gradient must be 'dist' or 'implicit', got {cfg.gradient!r}")
    res = trace(field, cams, cfg, uv, buffer=cfg.dist_buffer if cfg.gradient == "dist" else 0)
    queries = res.queries
    lap = time.perf_counter()
    parts = {"march": (res.queries, lap - start)}

    def _part(name: str, n: int) -> None:
        nonlocal lap
        now = time.perf_counter()
        parts[name] = (n, now - lap)
        lap = now
    H, W = cams.size
    shape = (cams.B, H, W) if uv is None else (cams.B, uv.shape[1])
    want_grad = torch.is_grad_enabled()

    o, d, dz = cams.rays(uv)
    o, d, dz = o.reshape(-1, 3), d.reshape(-1, 3), dz.reshape(-1)
    N = o.shape[0]
    dtype = o.dtype
    hit = res.hit
    h = hit.nonzero()[:, 0]
    t0 = res.t.to(dtype)

    t = torch.zeros(N, dtype=dtype, device=o.device)
    nrm = torch.zeros(N, 3, dtype=dtype, device=o.device)
    min_sdf = torch.zeros(N, dtype=dtype, device=o.device)

    with torch.enable_grad():
        if h.numel() and (normals or want_grad or silhouette):
            th, g, f0, n = _hit_step(field, o[h], d[h], t0[h], res, h, cfg, want_grad, normals)
            queries += n
            _part("surface", n)
            t = t.index_put((h,), th)
            nrm = nrm.index_put((h,), safe_normalize(g))
            min_sdf = min_sdf.index_put((h,), f0)
        elif h.numel():
            t = t.index_put((h,), t0[h])

        m = (~hit).nonzero()[:, 0]
        before = queries
        if m.numel():
            if silhouette and not want_grad:
                # Without a graph the march's own value stands where the ray sampled its
                # minimum itself (no query): re-evaluating every miss in float32 was 57% of a
                # 512 px frame of the fitted 8x512 decoder. The rest (a coarse-to-fine parent's
                # sample stands in, or none: outside the bounding sphere) are evaluated on their
                # own ray, with the marching field.
                own = res.own_min[m]
                min_sdf = min_sdf.index_put((m[own],), res.f_min[m[own]].to(dtype))
                u = m[~own]
                if u.numel():
                    with torch.no_grad():
                        F = marching(field, resolve_march_dtype(cfg, o.device))
                        ms, n = _miss_sdf(F, o[u], d[u], res.t_min[u].to(dtype), cfg)
                    queries += n
                    min_sdf = min_sdf.index_put((u,), ms)
            elif silhouette:
                ms, n = _miss_sdf(field, o[m], d[m], res.t_min[m].to(dtype), cfg)
                queries += n
                min_sdf = min_sdf.index_put((m,), ms)
            else:
                min_sdf = min_sdf.index_put((m,), res.abs_min[m].to(dtype))

        _part("misses", queries - before)
        sil = min_sdf  # min_abs_sdf keeps the surface values; the background hits' deepest f goes here
        if silhouette and background is not None and cfg.interior_samples > 0 and h.numel():
            bg = h[background.reshape(-1).to(hit.device)[h]]
            if bg.numel():
                fd, n = _deepest_sdf(field, o[bg], d[bg], t[bg].detach(), cfg)
                queries += n
                _part("interior", n)
                sil = min_sdf.index_put((bg,), torch.where(fd.detach() < min_sdf[bg].detach(), fd, min_sdf[bg]))

    if not want_grad:
        t, nrm, min_sdf, sil = t.detach(), nrm.detach(), min_sdf.detach(), sil.detach()
    hf = hit.to(dtype)
    pts = (o + t[:, None] * d) * hf[:, None]
    out = RenderOutput(
        depth=(t * dz * hf).reshape(shape),
        hit=hit.reshape(shape),
        normal=nrm.reshape(*shape, 3),
        min_abs_sdf=min_sdf.abs().reshape(shape),
        min_sdf=sil.reshape(shape),
        points=pts.reshape(*shape, 3),
        dist=t.reshape(shape),
        stats=None,
    )
    out.stats = RenderStats(queries, res.queries, res.steps, time.perf_counter() - start, int(h.numel()), parts)
    return out


def _hit_step(field, oh, dh, th0, res, h, cfg: StepConfig, want_grad: bool, normals: bool):
    """The differentiable step at the hits: distance [M], grad f [M, 3], f [M], queries."""
    f0, g = _surface_eval(field, oh, dh, th0, want_grad)
    queries = h.numel()
    gv = (g.detach() * dh.detach()).sum(-1)
    # Only converged hits are refined: a clipped hit (inside the object at the bounding
    # sphere) has |f| far above any threshold and no nearby surface to step to.
    near = f0.detach().abs() <= cfg.refine_max
    graze = (near & (gv.abs() < cfg.refine_guard)).nonzero()[:, 0] if cfg.refine else gv[:0].long()
    if graze.numel():
        # Grazing hits (silhouettes, edges) stop up to threshold / |grad f . v| short of the
        # surface: a few validated Newton steps, then the differentiable value again there.
        og, dg = oh[graze], dh[graze]
        tg, n = _refine_grazing(field, og.detach(), dg.detach(), th0[graze], f0[graze].detach(), gv[graze])
        fg, gg = _surface_eval(field, og, dg, tg, want_grad)
        queries += n + graze.numel()
        th0 = th0.index_put((graze,), tg)
        f0, g = f0.index_put((graze,), fg), g.index_put((graze,), gg)
        gv = gv.index_put((graze,), (gg.detach() * dg.detach()).sum(-1))
    t = th0
    if cfg.refine:
        # One Newton step along the ray from the gradient already needed for normals: the march
        # stops at |f| < threshold, which at oblique incidence leaves threshold / cos of depth.
        t = th0 - torch.where(near, f0.detach(), torch.zeros_like(f0)) / _guard(gv, cfg.refine_guard)
    if want_grad and cfg.gradient == "implicit":
        t = t - (f0 - f0.detach()) / _guard(gv, cfg.grad_guard)
    elif want_grad:
        t, n = _dist_depth(field, oh, dh, t, res, h, cfg)
        queries += n
    if want_grad and normals:
        # The normal must follow the surface point as it moves with the parameters (the
        # Hessian term): take grad f again at the differentiable point.
        _, g = _surface_eval(field, oh, dh, t, True)
        queries += h.numel()
    return t, g, f0, queries


def _surface_eval(field, o, d, t, want_grad: bool):
    """f and grad f at o + t d ([M]); with ``want_grad`` both keep their graphs (normal loss)."""
    x = o + t[:, None] * d
    if not x.requires_grad:
        x = x.detach().requires_grad_(True)
    f = field(x).to(o.dtype)
    (g,) = torch.autograd.grad(f.sum(), x, create_graph=want_grad)
    if not want_grad:
        f, g = f.detach(), g.detach()
    return f, g


def _refine_grazing(field, o, d, t, f, gv, iters: int = 3, guard: float = 1e-4, max_step: float = 0.05):
    """Newton steps along the ray, each kept only if it lowers |f|; returns (t [M], queries)."""
    n = 0
    for _ in range(iters):
        tn = t - (f / _guard(gv, guard)).clamp(-max_step, max_step)
        fn, gn = _surface_eval(field, o, d, tn, False)
        n += t.numel()
        ok = fn.abs() < f.abs()
        t, f, gv = torch.where(ok, tn, t), torch.where(ok, fn, f), torch.where(ok, (gn * d).sum(-1), gv)
    return t, n


def _dist_depth(field, oh, dh, t0h, res, h, cfg: StepConfig):
    """DIST's practical depth gradient over the buffer of smallest-|f| samples."""
    bt = res.buf_t[h].to(oh.dtype)  # [M, K]
    valid = torch.isfinite(res.buf_f[h])
    xk = oh[:, None, :] + bt[..., None] * dh[:, None, :]
    fk = field(xk[valid]).to(oh.dtype)
    resid = torch.zeros_like(bt).index_put((valid.nonzero(as_tuple=True)), fk - fk.detach())
    return t0h + cfg.dist_ratio * resid.sum(-1), int(valid.sum())


def _deepest_sdf(field, o, d, t_hit, cfg: TracerConfig):
    """The smallest f [M] from the hits t_hit to the bounding sphere's exit, differentiable at
    its sample (a min's gradient is its argument's); returns (values, queries)."""
    _, t_far, _ = ray_sphere(o.detach(), d.detach(), cfg.bound_radius, cfg.bound_center)
    k = cfg.interior_samples
    # Squared spacing: the first samples lie within a few thousandths of the radius of the hit
    # (thin parts: a wing, a chair's back), the last ones far apart across the sphere.
    s = (torch.arange(1, k + 1, dtype=o.dtype, device=o.device) / k) ** 2
    ts = t_hit[:, None] + (t_far - t_hit).clamp_min(0)[:, None] * s
    # The march's field (bf16 where the preset marches in bf16) and chunked evaluation: the
    # samples only choose the argmin, and the value there is evaluated again below at full
    # precision, with its gradient.
    F = QueryCounter(marching(field, resolve_march_dtype(cfg, o.device)), cfg.chunk)
    with torch.no_grad():
        xs = o.detach()[:, None] + ts[..., None] * d.detach()[:, None]
        fs = F(xs.reshape(-1, 3)).reshape(ts.shape)
    tj = ts.gather(1, fs.argmin(1, keepdim=True))[:, 0]
    return field(o + tj[:, None] * d).to(o.dtype), F.n + o.shape[0]


def _miss_sdf(field, o, d, t_min, cfg: MarchConfig):
    """Differentiable silhouette value of rays that hit nothing; returns (values [M], queries)."""
    _, _, ok = ray_sphere(o.detach(), d.detach(), cfg.bound_radius, cfg.bound_center)
    x = o + t_min[:, None] * d
    c = torch.as_tensor(cfg.bound_center, dtype=o.dtype, device=o.device)
    # Rays that never entered the bounding sphere: nearest sphere point plus the gap to it.
    r = (x - c).norm(dim=-1, keepdim=True).clamp_min(1e-12)
    on_sphere = c + (x - c) / r * cfg.bound_radius
    gap = (r[:, 0] - cfg.bound_radius).clamp_min(0)
    x = torch.where(ok[:, None], x, on_sphere)
    f = field(x).to(o.dtype)
    return torch.where(ok, f, f + gap), x.shape[0]
