"""Tracer and renderer against closed-form intersections, a naive reference and finite differences."""
import dataclasses
import math

import pytest
import torch

import dist_core as dc
from dist_core import analytic as A
from dist_core import losses
from helpers import Counting, boundary_band, check_finite, front_camera, truth

PRESETS = ["parallel", "dynamic", "aggressive", "dist", "dist100", "fast", "fast-secant"]


# ---- correctness against closed form ---------------------------------------------------------

@pytest.mark.parametrize("shape", ["sphere", "box"])
def test_dist_preset_depth_and_silhouette_match_closed_form(shape):
    field = A.Sphere(0.5) if shape == "sphere" else A.Transformed(A.Box((0.4, 0.3, 0.35)), R=dc.so3_exp(torch.tensor([0.3, 0.5, 0.1])))
    cams = front_camera((96, 128), B=2)
    with torch.no_grad():
        out = dc.render(field, cams, dc.TracerConfig.preset("dist"))
    _, z = truth(field, cams)
    true_hit = torch.isfinite(z)
    both = out.hit & true_hit
    assert both.sum() > 2000
    assert (out.depth[both] - z[both]).abs().max() <= 1e-3
    away = ~boundary_band(true_hit)
    agree = (out.hit == true_hit)[away].float().mean()
    assert agree >= 0.995


@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_finds_the_chair(preset):
    field = A.chair()
    cams = front_camera((48, 64), B=2)
    with torch.no_grad():
        out = dc.render(field, cams, dc.TracerConfig.preset(preset))
    _, z = truth(field, cams)
    true_hit = torch.isfinite(z)
    both = out.hit & true_hit
    err = (out.depth[both] - z[both]).abs()
    assert err.median() < 1e-4
    assert (out.hit == true_hit)[~boundary_band(true_hit)].float().mean() > 0.98


@pytest.mark.parametrize("aggressive", [1.0, 1.5])
def test_batched_tracer_matches_naive_per_ray_loop(aggressive):
    field = A.chair()
    cams = front_camera((12, 16), B=1)
    base = dict(aggressive=aggressive, dynamic=True)
    with torch.no_grad():
        naive = dc.render(field, cams, dc.TracerConfig.preset("naive", **base))
        fast = dc.render(field, cams, dc.TracerConfig.preset("parallel", **base))
    assert torch.equal(naive.hit, fast.hit)
    torch.testing.assert_close(naive.dist, fast.dist, atol=1e-5, rtol=0)
    torch.testing.assert_close(naive.min_abs_sdf, fast.min_abs_sdf, atol=1e-5, rtol=0)
    # The naive loop evaluates exactly what the dynamic batched march evaluates.
    assert naive.stats.march_queries == fast.stats.march_queries


@pytest.mark.parametrize("preset", ["naive", "parallel", "dist", "fast"])
def test_query_count_is_exact(preset):
    field = Counting(A.Sphere(0.5))
    cams = front_camera((16, 20) if preset == "naive" else (48, 64))
    out = dc.render(field, cams, dc.TracerConfig.preset(preset))
    assert out.stats.queries == field.n


def test_parallel_counts_every_ray_every_step_and_schedules_save_queries():
    field = A.chair()
    cams = front_camera((48, 64))
    _, _, inside = dc.rays.ray_sphere(*[a.reshape(-1, 3) for a in cams.rays()[:2]], 1.0)
    q = {}
    with torch.no_grad():
        for p in ["parallel", "dynamic", "aggressive", "dist"]:
            q[p] = dc.render(field, cams, dc.TracerConfig.preset(p), silhouette=False, normals=False).stats.march_queries
    assert q["parallel"] == int(inside.sum()) * 50
    assert q["parallel"] > q["dynamic"] > q["aggressive"] > q["dist"]


def test_unknown_preset_and_gradient_are_errors():
    with pytest.raises(ValueError, match="unknown tracer preset"):
        dc.TracerConfig.preset("nope")
    with pytest.raises(ValueError, match="gradient"):
        dc.render(A.Sphere(), front_camera((8, 8)), dc.TracerConfig.preset("dist", gradient="magic"))


@pytest.mark.parametrize("preset", ["naive", "parallel", "dynamic", "aggressive", "dist", "dist100", "fast", "fast-secant",
                                    "reference"])
def test_tracer_config_is_the_march_preset_plus_step_defaults(preset):
    cfg = dc.TracerConfig.preset(preset, gradient="implicit", max_steps=77)
    assert isinstance(cfg, dc.MarchConfig) and isinstance(cfg, dc.StepConfig)
    march = dc.MarchConfig.preset(preset, max_steps=77)
    assert type(march) is dc.MarchConfig
    want = {**march.to_dict(), **dataclasses.asdict(dc.StepConfig(gradient="implicit"))}
    assert cfg.to_dict() == want and list(cfg.to_dict())[: len(march.to_dict())] == list(march.to_dict())
    moved = dataclasses.replace(cfg, dist_ratio=2.0, threshold=1e-3)
    assert type(moved) is dc.TracerConfig and (moved.dist_ratio, moved.threshold, moved.gradient) == (2.0, 1e-3, "implicit")
    with pytest.raises(TypeError):
        dc.MarchConfig.preset(preset, gradient="dist")  # a step setting is not the march's


def test_trace_takes_march_settings_and_keeps_the_requested_buffer():
    field, cams = A.chair(), front_camera((24, 32))
    cfg = dc.TracerConfig.preset("dist")
    res = dc.trace(field, cams, dc.MarchConfig.preset("dist"), buffer=cfg.dist_buffer)
    out = dc.render(field, cams, cfg, silhouette=False, normals=False)
    assert res.buf_t.shape == (24 * 32, cfg.dist_buffer) and res.queries == out.stats.march_queries
    assert torch.equal(res.hit, out.hit.reshape(-1))
    assert dc.trace(field, cams, cfg).buf_t is None
    sim = dc.SimilarityField(field, dc.Sim3(torch.tensor([0.5]), torch.zeros(3), torch.tensor([0.1, 0.0, 0.0])))
    for base in (dc.MarchConfig.preset("dist"), cfg):
        bounded = sim.bounded(base)
        assert type(bounded) is type(base) and bounded.bound_center == pytest.approx((0.1, 0.0, 0.0))
        assert bounded.bound_radius == pytest.approx(math.exp(0.5))
        # Lengths are canonical: the world's are s times them (DeepSDF's clamp stays 0.1 canonical).
        for k in ("clamp", "threshold", "min_thickness", "coarse_threshold"):
            assert getattr(bounded, k) == pytest.approx(getattr(base, k) * math.exp(0.5)), k
        assert not hasattr(base, "refine_max") or bounded.refine_max == pytest.approx(base.refine_max * math.exp(0.5))


@pytest.mark.parametrize("scale", [0.3, 3.0])
def test_a_scaled_world_marches_like_the_canonical_one(scale):
    """The same scene in a world s times larger (COLMAP's arbitrary units) takes the same
    steps: the same hits, s times the depth, and nearly the same queries (only rounding
    differs). Unscaled settings marched a scale-3 world with a third of the clamp."""
    field, cams = A.chair(), front_camera((32, 40), B=2)
    cfg = dc.TracerConfig.preset("dist", gradient="implicit")
    ident = dc.SimilarityField(field, dc.Sim3(torch.zeros(1), torch.zeros(3), torch.zeros(3)))
    canon = dc.render(ident, cams, ident.bounded(cfg), normals=False)
    big = dc.SimilarityField(field, dc.Sim3(torch.tensor([math.log(scale)]), torch.zeros(3), torch.zeros(3)))
    world_cams = dc.Camera(cams.K, cams.R, cams.t * scale, cams.size)
    world = dc.render(big, world_cams, big.bounded(cfg), normals=False)
    assert (world.hit != canon.hit).sum() <= 2
    both = world.hit & canon.hit
    torch.testing.assert_close(world.depth[both], scale * canon.depth[both], rtol=1e-4, atol=1e-4 * scale)
    assert abs(world.stats.march_queries / canon.stats.march_queries - 1) < 0.01


# ---- gradients --------------------------------------------------------------------------------

def _interior(out, z_true, margin=3):
    m = out.hit & torch.isfinite(z_true)
    return m & ~torch.nn.functional.max_pool2d((~m).float()[:, None], 2 * margin + 1, 1, margin)[:, 0].bool()


def test_implicit_gradient_wrt_radius_and_camera_matches_finite_differences():
    sphere = A.Sphere(0.5)
    cfg = dc.TracerConfig.preset("dist", gradient="implicit")
    cams = front_camera((48, 64))
    t = cams.t.clone().requires_grad_(True)
    cams_g = dc.Camera(cams.K, cams.R, t, cams.size)
    out = dc.render(sphere, cams_g, cfg)
    _, z = truth(sphere, cams)
    m = _interior(out, z)
    w = torch.rand(m.sum())
    (out.depth[m] * w).sum().backward()
    g_r, g_t = sphere.radius.grad.item(), t.grad[0].clone()

    def objective(r=0.5, dt=torch.zeros(3)):
        s = A.Sphere(r)
        c = dc.Camera(cams.K, cams.R, cams.t + dt, cams.size)
        with torch.no_grad():
            o = dc.render(s, c, dc.TracerConfig.preset("reference"))
        return (o.depth[m].double() * w.double()).sum().item()

    h = 1e-3
    fd_r = (objective(0.5 + h) - objective(0.5 - h)) / (2 * h)
    assert abs(g_r - fd_r) / abs(fd_r) < 1e-2
    for k in range(3):
        e = torch.zeros(3)
        e[k] = h
        fd = (objective(dt=e) - objective(dt=-e)) / (2 * h)
        assert abs(g_t[k].item() - fd) <= 1e-2 * max(abs(fd), 0.05 * abs(fd_r)), (k, g_t[k].item(), fd)


def test_implicit_gradient_gradcheck_float64():
    cams = front_camera((6, 8), dist=2.0, f=6.0, dtype=torch.float64)
    cfg = dc.TracerConfig.preset("dist", gradient="implicit", threshold=1e-10, max_steps=200)
    with torch.no_grad():
        hit = dc.render(A.Sphere(0.5).double(), cams, cfg).hit
    assert hit.sum() >= 4

    def depth_of(radius, t):
        s = A.Sphere(0.5).double()
        s.radius = torch.nn.Parameter(radius) if False else None
        return None

    def fn(radius, tz):
        field = _SphereFn(radius)
        c = dc.Camera(cams.K, cams.R, cams.t + torch.stack([0 * tz, 0 * tz, tz], -1), cams.size)
        out = dc.render(field, c, cfg)
        return out.depth[hit]

    r = torch.tensor(0.5, dtype=torch.float64, requires_grad=True)
    tz = torch.tensor(0.0, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(fn, (r, tz), eps=1e-6, atol=1e-5, rtol=1e-4)


class _SphereFn(dc.Field):
    """A sphere whose radius is a plain tensor input (for gradcheck)."""

    def __init__(self, radius):
        super().__init__()
        self.radius = radius

    def forward(self, x):
        return x.norm(dim=-1) - self.radius


def test_dist_gradient_has_the_right_sign():
    sphere = A.Sphere(0.5)
    cams = front_camera((32, 40))
    out = dc.render(sphere, cams, dc.TracerConfig.preset("dist", gradient="dist"))
    out.depth[out.hit].sum().backward()
    # A larger sphere is nearer the camera: depth falls as the radius grows.
    assert sphere.radius.grad < 0


def test_silhouette_loss_pulls_toward_the_target_mask():
    cams = front_camera((32, 40))
    big = A.Sphere(0.6)
    with torch.no_grad():
        target = dc.render(big, cams).hit
    small = A.Sphere(0.4)
    loss = losses.silhouette_loss(dc.render(small, cams), target)
    loss.backward()
    assert loss > 0 and small.radius.grad < 0  # growing the small sphere lowers the loss
    large = A.Sphere(0.8)
    losses.silhouette_loss(dc.render(large, cams), target).backward()
    assert large.radius.grad > 0


def test_background_hits_report_the_deepest_sdf_along_the_ray():
    """Closed form: along a ray through a sphere, the smallest f is (the ray's distance from
    the centre) - r, at the centre's foot; its gradient in the centre is minus the unit vector
    from the centre to that foot."""
    center = torch.tensor([0.05, -0.1, 0.0])
    sphere = A.Sphere(0.5, center.tolist())
    cams = front_camera((24, 32))
    out = dc.render(sphere, cams, dc.TracerConfig.preset("dist"), background=torch.ones(1, 24, 32, dtype=torch.bool))
    o, d, _ = cams.rays()
    o, d = o.reshape(1, 24, 32, 3).double(), d.reshape(1, 24, 32, 3).double()
    foot = o + ((center.double() - o) * d).sum(-1, keepdim=True) * d
    deepest = (foot - center.double()).norm(dim=-1) - 0.5
    h = out.hit
    assert h.sum() > 100
    # A sampled minimum is never below the true one, and above it by at most half the local
    # sample spacing (|t - t_foot| where the chord passes near the centre: ~0.05 / 2 there).
    err = out.min_sdf[h].double() - deepest[h]
    assert err.min() >= -1e-5 and err.max() < 0.03 and err.median() < 2e-3
    out.min_sdf[h].sum().backward()
    u = (foot - center.double()) / (foot - center.double()).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(sphere.center.grad.double(), -u[h].sum(0), atol=0.05 * h.sum().item() ** 0.5, rtol=0.02)
    # min_abs_sdf stays the smallest |f| (the surface value), misses keep theirs, and without
    # background pixels hits keep their surface value in min_sdf too.
    assert out.min_abs_sdf[h].max() < 1e-3
    with torch.no_grad():
        plain = dc.render(sphere, cams, dc.TracerConfig.preset("dist"))
    assert plain.min_sdf[plain.hit].abs().max() < 1e-3
    torch.testing.assert_close(out.min_sdf[~h].detach(), plain.min_sdf[~h])


@pytest.mark.skipif(not dc.precision.bf16_supported(), reason="no fast bf16 on this CPU")
def test_deepest_sdf_sampled_in_bf16_matches_float32_and_keeps_its_gradient():
    """The interior samples run in the march's dtype (bf16 with ``fast``) only to pick the
    argmin; the value there is evaluated again in float32, so it matches a float32 sampling
    to within the bf16 error of the choice, and its gradient flows."""
    dec, code = _fitted_small_decoder()
    cams = front_camera((24, 32))
    bg = torch.ones(1, 24, 32, dtype=torch.bool)
    code = code.clone().requires_grad_(True)
    outs = {}
    for dtype in ("bfloat16", "float32"):
        cfg = dc.TracerConfig.preset("fast", march_dtype=dtype)
        outs[dtype] = dc.render(dec.bind(code), cams, cfg, background=bg)
    a, b = outs["bfloat16"], outs["float32"]
    both = a.hit & b.hit
    assert both.sum() > 100
    assert (b.min_sdf[both] < -0.05).float().mean() > 0.5  # deep values, not surface ones
    assert (a.min_sdf[both] - b.min_sdf[both]).abs().max() < 5e-3
    (g,) = torch.autograd.grad(a.min_sdf[both].sum(), code)
    assert torch.isfinite(g).all() and g.abs().sum() > 0


@pytest.mark.parametrize("preset", ["aggressive", "dist"])
def test_silhouette_values_without_a_graph_equal_the_differentiable_ones(preset):
    """Without grad a miss reuses the march's own sample where it has one (no query) and is
    evaluated on its own ray otherwise: the values are those of the differentiable render."""
    field = A.chair()
    cams = _cam_at(2.5, size=(40, 48), f=30.0)  # wide: some rays miss the bounding sphere
    cfg = dc.TracerConfig.preset(preset, gradient="implicit")
    diff = dc.render(field, cams, cfg, normals=False)
    with torch.no_grad():
        plain = dc.render(field, cams, cfg, normals=False)
    miss = ~diff.hit
    assert torch.equal(diff.hit, plain.hit) and miss.sum() > 500
    torch.testing.assert_close(plain.min_sdf[miss], diff.min_sdf[miss].detach(), atol=1e-6, rtol=0)
    assert plain.stats.queries < diff.stats.queries


@pytest.mark.skipif(not dc.precision.bf16_supported(), reason="no fast bf16 on this CPU")
def test_silhouette_values_without_a_graph_follow_the_bf16_march():
    dec, code = _fitted_small_decoder()
    field = dec.bind(code)
    cams = _cam_at(2.5, size=(40, 48), f=30.0)
    cfg = dc.TracerConfig.preset("fast")
    diff = dc.render(field, cams, cfg, normals=False)
    with torch.no_grad():
        plain = dc.render(field, cams, cfg, normals=False)
    miss = ~diff.hit & ~plain.hit
    assert miss.sum() > 500
    assert (plain.min_sdf[miss] - diff.min_sdf[miss].detach()).abs().max() < 5e-3


def test_silhouette_gradient_lifts_a_plate_seen_from_above_toward_its_mask():
    """A plate (a wing) seen from 30 degrees above, wider than its mask and 0.08 below it:
    descent must raise it. With f at the surface point the false hits on its top push it
    down instead (the plane prior's failure: the gradient in height had the wrong sign)."""
    eyes = [[2 * math.cos(a) * math.cos(0.52), 2 * math.sin(0.52), 2 * math.sin(a) * math.cos(0.52)]
            for a in (0.3, 1.9, 3.5, 5.1)]
    cams = dc.Camera.look_at(eyes, [0, 0, 0], [0, 1, 0], (40.0, 40.0, 16.0, 12.0), (24, 32))
    with torch.no_grad():
        target = dc.render(A.Plate(0.04, (0.45, 0.25), (0.0, 0.08, 0.0), normal_axis=1), cams).hit
    grad_y = {}
    for name, background in (("deepest", ~target), ("surface", None)):
        plate = A.Plate(0.04, (0.6, 0.25), (0.0, 0.0, 0.0), normal_axis=1)
        loss = losses.silhouette_loss(dc.render(plate, cams, background=background), target)
        loss.backward()
        assert loss > 0
        grad_y[name] = plate.center.grad[1].item()
    assert grad_y["deepest"] < 0 < grad_y["surface"]


# ---- hard cases: finite everywhere and right where a closed form exists ------------------------

def _cam_at(z, size=(24, 32), f=None):
    H, W = size
    f = f or 1.2 * W
    return dc.Camera.look_at([0.0, 0.0, z], [0, 0, 0], [0, 1, 0], (f, f, W / 2, H / 2), size)


def _uv_cam(z, offsets):
    """One view at (0,0,z) with one pixel per ray passing at each distance in ``offsets`` from the origin."""
    f = 100.0
    cam = dc.Camera.look_at([0.0, 0.0, z], [0, 0, 0], [0, 1, 0], (f, f, 0.0, 0.0), (1, 1))
    u = torch.tensor([f * math.tan(math.asin(o / z)) for o in offsets])
    uv = torch.stack([u, torch.zeros_like(u)], -1)[None]
    return cam, uv


@pytest.mark.parametrize("gradient", ["dist", "implicit"])
def test_hard_case_01_grazing_rays(gradient):
    r = 0.5
    offsets = [r - 1e-4, r - 5e-5, r + 1e-4, r + 2e-4]
    cam, uv = _uv_cam(2.0, offsets)
    sphere = A.Sphere(r)
    cfg = dc.TracerConfig.preset("dist", gradient=gradient, max_steps=200)
    out = dc.render(sphere, cam, cfg, uv=uv)
    for k in ("depth", "normal", "min_sdf"):
        assert torch.isfinite(getattr(out, k)).all()
    assert out.hit[0, 0] and not out.hit[0, 2] and not out.hit[0, 3]
    o, d, dz = cam.rays(uv)
    t_true = sphere.intersect(o[0].double(), d[0].double())
    # |f| < 5e-5 at grazing incidence pins t only to ~sqrt(2 r eps): a few 1e-3.
    assert abs(out.dist[0, 0].item() - t_true[0].item()) < 1e-2
    # The min |f| of a miss is the ray's distance from the sphere (closed form).
    torch.testing.assert_close(out.min_abs_sdf[0, 2:], torch.tensor([1e-4, 2e-4]), atol=3e-5, rtol=0)
    (out.depth[out.hit].sum() + out.min_sdf.sum()).backward()
    assert torch.isfinite(sphere.radius.grad)
    if gradient == "implicit":
        assert sphere.radius.grad.abs() <= 2 / cfg.grad_guard  # guarded 1 / (grad f . v)


def test_hard_case_02_rays_missing_bounding_sphere_and_object():
    sphere = A.Sphere(0.3)
    cams = _cam_at(2.5, size=(24, 32), f=12.0)  # wide view: corners miss the bounding sphere
    out = check_finite(sphere, cams, dc.TracerConfig.preset("dist"), [sphere.radius], mask=torch.ones(1, 24, 32, dtype=torch.bool))
    o, d, _ = cams.rays()
    _, _, in_bound = dc.rays.ray_sphere(o.reshape(-1, 3), d.reshape(-1, 3), 1.0)
    in_bound = in_bound.reshape(1, 24, 32)
    assert (~in_bound).any() and (in_bound & ~out.hit).any()
    assert not out.hit[~in_bound].any()
    assert (out.depth[~out.hit] == 0).all()
    # Inside the bounding sphere a miss reports |f| at its best marched sample (DIST): never below
    # the ray's true distance from the sphere, and above it by at most the error of sampling a
    # smooth minimum at steps of <= alpha * clamp = 0.15.
    miss = in_bound & ~out.hit
    line = torch.linalg.cross(o.reshape(1, 24, 32, 3), d.reshape(1, 24, 32, 3), dim=-1).norm(dim=-1)
    gap = out.min_abs_sdf[miss] - (line - 0.3)[miss]
    assert gap.min() >= -1e-5 and gap.max() < 1e-2
    # Rays outside the bounding sphere still get a value growing with their distance to it.
    assert (out.min_sdf[~in_bound] > 0.7 - 1e-3).all()


def test_hard_case_03_camera_inside_bounding_sphere_and_inside_object():
    sphere = A.Sphere(0.3)
    cams = _cam_at(0.9)
    out = check_finite(sphere, cams, dc.TracerConfig.preset("dist"), [sphere.radius])
    t_true, z_true = truth(sphere, cams)
    both = out.hit & torch.isfinite(z_true)
    assert both.sum() > 50 and (out.depth[both] - z_true[both]).abs().max() < 1e-3
    # Inside the object every ray sees the surface from inside: its exit point.
    big = A.Sphere(0.5)
    cams_in = dc.Camera.look_at([0.0, 0.0, 0.2], [0, 0, -1], [0, 1, 0], (20.0, 20.0, 16, 12), (24, 32))
    out = check_finite(big, cams_in, dc.TracerConfig.preset("dist"), [big.radius])
    _, z_in = truth(big, cams_in)
    assert out.hit.all()
    assert (out.depth - z_in).abs().max() < 1e-3


def test_hard_case_04_camera_very_far_and_very_near():
    sphere = A.Sphere(0.5)
    far = dc.Camera.look_at([0.0, 0.0, 100.0], [0, 0, 0], [0, 1, 0], (3000.0, 3000.0, 16, 12), (24, 32))
    out = check_finite(sphere, far, dc.TracerConfig.preset("dist"), [sphere.radius])
    _, z = truth(sphere, far)
    both = out.hit & torch.isfinite(z)
    assert both.sum() > 100 and (out.depth[both] - z[both]).abs().max() < 2e-3
    near = dc.Camera.look_at([0.0, 0.0, 0.51], [0, 0, 0], [0, 1, 0], (16.0, 16.0, 16, 12), (24, 32))
    out = check_finite(sphere, near, dc.TracerConfig.preset("dist"), [sphere.radius])
    _, z = truth(sphere, near)
    both = out.hit & torch.isfinite(z)
    assert both.sum() > 100 and (out.depth[both] - z[both]).abs().max() < 1e-3
    assert abs(out.depth[0, 12, 16].item() - 0.01) < 1e-3


@pytest.mark.parametrize("preset", ["aggressive", "dist", "fast", "fast-secant"])
def test_hard_case_05_thin_plate_is_not_tunnelled(preset):
    plate = A.Plate(thickness=0.004, half_extent=(0.5, 0.5))  # far thinner than a 0.15 step
    cams = _cam_at(2.0, f=40.0)
    cfg = dc.TracerConfig.preset(preset)
    out = check_finite(plate, cams, cfg, [])
    _, z = truth(plate, cams)
    true_hit = torch.isfinite(z)
    assert true_hit.sum() > 100
    assert out.hit[true_hit].all()
    assert (out.depth[true_hit] - z[true_hit]).abs().max() < 1e-3


def test_hard_case_06_first_of_several_surfaces():
    near = A.Sphere(0.2, center=(0.0, 0.0, 0.5))
    behind = A.Box((0.6, 0.6, 0.1), center=(0.0, 0.0, -0.3))
    field = A.Union(near, behind)
    cams = _cam_at(2.5, f=40.0)
    out = check_finite(field, cams, dc.TracerConfig.preset("dist"), [near.radius])
    _, z = truth(field, cams)
    both = out.hit & torch.isfinite(z)
    assert (out.depth[both] - z[both]).abs().max() < 1e-3
    # The centre pixel sees the small sphere (front at depth 1.8), not the box (2.7) behind it.
    assert abs(out.depth[0, 12, 16].item() - 1.8) < 5e-3


@pytest.mark.parametrize("kind", ["scaled0.3", "scaled3", "clamped"])
def test_hard_case_07_fields_that_are_not_distances(kind):
    sphere = A.Sphere(0.5)
    field = {"scaled0.3": A.Scaled(sphere, 0.3), "scaled3": A.Scaled(sphere, 3.0), "clamped": A.Clamped(sphere, 0.1)}[kind]
    cams = _cam_at(2.5)
    out = check_finite(field, cams, dc.TracerConfig.preset("dist", max_steps=100), [sphere.radius])
    _, z = truth(sphere, cams)
    true_hit = torch.isfinite(z)
    both = out.hit & true_hit
    assert (out.hit == true_hit)[~boundary_band(true_hit)].all()
    assert (out.depth[both] - z[both]).abs().max() < 1e-3


def test_hard_case_08_empty_and_full_shapes():
    cams = _cam_at(2.5, f=20.0)
    cfg = dc.TracerConfig.preset("dist")
    empty = A.Constant(1.0)
    out = check_finite(empty, cams, cfg, [empty.value], mask=torch.ones(1, 24, 32, dtype=torch.bool))
    assert not out.hit.any()
    loss = losses.silhouette_loss(dc.render(empty, cams, cfg), torch.ones(1, 24, 32, dtype=torch.bool))
    loss.backward()
    assert loss > 0 and empty.value.grad > 0  # lowering the field grows the silhouette
    full = A.Constant(-1.0)
    out = check_finite(full, cams, cfg, [full.value], mask=torch.zeros(1, 24, 32, dtype=torch.bool))
    o, d, dz = cams.rays()
    t0, _, in_bound = dc.rays.ray_sphere(o.reshape(-1, 3), d.reshape(-1, 3), 1.0)
    assert torch.equal(out.hit.reshape(-1), in_bound)
    torch.testing.assert_close(out.dist.reshape(-1)[in_bound], t0[in_bound], atol=1e-5, rtol=0)
    full.value.grad = None
    losses.silhouette_loss(dc.render(full, cams, cfg), torch.zeros(1, 24, 32, dtype=torch.bool)).backward()
    assert full.value.grad < 0  # raising the field shrinks the silhouette


def test_hard_case_09_zero_field_gradient_at_the_hit():
    point = A.Sphere(0.0)  # a point: the surface is the centre, where |x| has no gradient
    cams = dc.Camera.look_at([0.0, 0.0, 2.0], [0, 0, 0], [0, 1, 0], (10.0, 10.0, 0.5, 0.5), (1, 1))
    cfg = dc.TracerConfig.preset("dist", gradient="implicit", max_steps=100)
    out = check_finite(point, cams, cfg, [point.radius])
    assert torch.isfinite(out.normal).all()


def test_hard_case_10_implicit_denominator_near_zero_is_guarded():
    r = 0.5
    cam, uv = _uv_cam(2.0, [r - 1e-6])  # grad f . v ~ 2e-3 at the hit
    sphere = A.Sphere(r)
    cfg = dc.TracerConfig.preset("dist", gradient="implicit", grad_guard=1e-2, max_steps=200)
    out = dc.render(sphere, cam, cfg, uv=uv)
    assert out.hit.all()
    out.depth.sum().backward()
    g = sphere.radius.grad
    assert torch.isfinite(g) and g.abs() <= 1 / cfg.grad_guard + 1e-3


def test_hard_case_11_sizes_not_divisible_by_c2f_scales():
    sphere = A.Sphere(0.5)
    cams = front_camera((95, 127))
    out = check_finite(sphere, cams, dc.TracerConfig.preset("dist"), [sphere.radius])
    assert out.depth.shape == (1, 95, 127)
    _, z = truth(sphere, cams)
    true_hit = torch.isfinite(z)
    both = out.hit & true_hit
    assert (out.depth[both] - z[both]).abs().max() < 1e-3
    assert (out.hit == true_hit)[~boundary_band(true_hit)].float().mean() >= 0.995
    # Edge pixels (the partial coarse blocks) are traced too.
    assert out.hit[:, :, -1].sum() == true_hit[:, :, -1].sum()


def test_hard_case_12_one_view_sees_nothing():
    sphere = A.Sphere(0.5)
    eyes = torch.tensor([[0.0, 0.0, 2.5], [0.0, 0.0, 2.5]])
    cams = dc.Camera.look_at(eyes[:1], [0, 0, 0], [0, 1, 0], (40.0, 40.0, 16, 12), (24, 32))
    away = dc.Camera.look_at(eyes[1:], [0, 0, 5.0], [0, 1, 0], (40.0, 40.0, 16, 12), (24, 32))
    both = dc.Camera(torch.cat([cams.K, away.K]), torch.cat([cams.R, away.R]), torch.cat([cams.t, away.t]), (24, 32))
    out = check_finite(sphere, both, dc.TracerConfig.preset("dist"), [sphere.radius], mask=torch.ones(2, 24, 32, dtype=torch.bool))
    assert out.hit[0].any() and not out.hit[1].any()
    alone = dc.render(sphere, cams, dc.TracerConfig.preset("dist"))
    torch.testing.assert_close(out.depth[0], alone.depth[0])


def test_hard_case_13_huge_code_norm():
    dec = dc.Decoder(dc.DecoderSpec.preset("small"))
    code = torch.randn(dec.spec.code_size) * 1e4
    code.requires_grad_(True)
    field = dec.bind(code)
    cams = _cam_at(2.5, f=20.0)
    check_finite(field, cams, dc.TracerConfig.preset("dist"), [code] + list(dec.parameters()), mask=torch.ones(1, 24, 32, dtype=torch.bool))


def test_hard_case_14_degenerate_intrinsics_raise_a_clear_error():
    cams = dc.Camera.look_at([0.0, 0.0, 2.5], [0, 0, 0], [0, 1, 0], (0.0, 30.0, 16, 12), (24, 32))
    with pytest.raises(ValueError, match="degenerate intrinsics in view 0"):
        dc.render(A.Sphere(0.5), cams)


@pytest.mark.parametrize("shape", ["sphere", "box", "chair"])
def test_low_precision_march_and_its_secant_finish_match_closed_form(shape):
    """A bf16 march hands its rays to float32 steps over-relaxed toward the root their last two
    samples predict. Analytic fields march as themselves, so this checks the hand-over and the
    finish alone: depth on the closed form as closely as the float32 march, same hits."""
    field = {"sphere": A.Sphere(0.5), "chair": A.chair(),
             "box": A.Transformed(A.Box((0.4, 0.3, 0.35)), R=dc.so3_exp(torch.tensor([0.3, 0.5, 0.1])))}[shape]
    cams = front_camera((48, 64), B=2)
    with torch.no_grad():
        ref = dc.render(field, cams, dc.TracerConfig.preset("dist"))
        low = dc.render(field, cams, dc.TracerConfig.preset("dist", march_dtype="bfloat16", finish_secant=True))
    _, z = truth(field, cams)
    true_hit = torch.isfinite(z)
    away = ~boundary_band(true_hit)
    assert torch.equal(low.hit[away], true_hit[away])
    both, both_ref = low.hit & true_hit, ref.hit & true_hit
    err, err_ref = (low.depth[both] - z[both]).abs(), (ref.depth[both_ref] - z[both_ref]).abs()
    assert both.sum() > 500
    assert torch.quantile(err.double(), 0.99) <= max(torch.quantile(err_ref.double(), 0.99), 1e-6)
    assert err.max() <= err_ref.max() + 1e-6


def test_hard_case_15_bf16_march_matches_fp32():
    dec, code = _fitted_small_decoder()
    field = dec.bind(code)
    cams = front_camera((48, 64), B=2)
    with torch.no_grad():
        ref = dc.render(field, cams, dc.TracerConfig.preset("dist"))
        low = dc.render(field, cams, dc.TracerConfig.preset("dist", march_dtype="bfloat16"))
    assert ref.hit.sum() > 500
    away = ~boundary_band(ref.hit)
    assert torch.equal(ref.hit[away], low.hit[away])
    both = ref.hit & low.hit & away
    assert (ref.depth[both] - low.depth[both]).abs().max() < 2e-3
    assert (ref.depth[both] - low.depth[both]).abs().median() < 1e-4


def _fitted_small_decoder():
    """A small decoder fitted in a second to a sphere of radius 0.5 (a realistic, non-analytic field)."""
    torch.manual_seed(0)
    dec = dc.Decoder(dc.DecoderSpec(code_size=8, dims=[64] * 4, dropout=(), norm_layers=(0, 1, 2, 3), latent_in=(2,), weight_norm=True))
    code = torch.zeros(8)
    opt = torch.optim.Adam(dec.parameters(), lr=2e-3)
    for _ in range(300):
        x = torch.rand(2048, 3) * 2 - 1
        target = (x.norm(dim=-1) - 0.5).clamp(-0.1, 0.1)
        pred = dec(torch.cat([code.expand(2048, 8), x], -1))[:, 0]
        loss = (pred - target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    dec.eval()
    return dec, code


@pytest.mark.parametrize("shape", ["box", "chair"])
def test_secant_aimed_finest_scale_matches_closed_form_with_fewer_queries(shape):
    """Coarse-to-fine children start near the surface, often at oblique incidence, where
    plain and aggressive steps close in geometrically. Aiming the finest scale's steps past
    the root the last two samples predict must find the same pixels, as deep, for fewer
    queries. The box is turned so that most of its faces are seen at grazing angles; there a
    child can also start just inside a face (its parent's free stretch is exact only to second
    order), and steps back of |f| alone left such a pixel inside after all 59 of its steps (a
    hole in the silhouette); doubling steps back get it out."""
    field = {"chair": A.chair(),
             "box": A.Transformed(A.Box((0.45, 0.3, 0.35)), R=dc.so3_exp(torch.tensor([1.1, 0.4, 0.2])))}[shape]
    cams = front_camera((96, 128), B=2)
    base = dc.TracerConfig.preset("fast", march_dtype="float32", c2f_secant=False)
    with torch.no_grad():
        plain = dc.render(field, cams, base)
        aimed = dc.render(field, cams, dataclasses.replace(base, c2f_secant=True))
    _, z = truth(field, cams)
    true_hit = torch.isfinite(z)
    away = ~boundary_band(true_hit)
    assert torch.equal(aimed.hit[away], true_hit[away])
    both, both_p = aimed.hit & true_hit, plain.hit & true_hit
    assert both.sum() > 2000
    err, err_p = (aimed.depth[both] - z[both]).abs(), (plain.depth[both_p] - z[both_p]).abs()
    assert torch.quantile(err[away[both]].double(), 0.99) <= max(torch.quantile(err_p[away[both_p]].double(), 0.99), 1e-5)
    # Measured (fast's 4, 4, 4, 4 steps): box 55,482 against 81,985; chair 52,576 against 60,569
    # (misses dominate there).
    assert aimed.stats.march_queries < {"box": 0.85, "chair": 0.95}[shape] * plain.stats.march_queries
