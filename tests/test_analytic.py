"""Analytic fields checked against independent truth (dense sampling, geometry, autograd)."""
import copy
import math
import zlib

import pytest
import torch
from torch.func import functional_call

from dist_core.analytic import (
    Box,
    Capsule,
    Clamped,
    Constant,
    Difference,
    Intersection,
    Plate,
    RoundedBox,
    Scaled,
    Sphere,
    Torus,
    Transformed,
    Union,
    chair,
)
from dist_core.field import Field
from dist_core.rays import ray_sphere

D = torch.float64
DT = 1e-3  # brute-force sampling step along rays


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _unit(v):
    return v / v.norm(dim=-1, keepdim=True)


def _rotation(seed):
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=_gen(seed), dtype=D))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


# ---------------------------------------------------------------- brute-force ray truth

@torch.no_grad()
def _eval(field, pts, chunk=400_000):
    return torch.cat([field(pts[i:i + chunk]) for i in range(0, pts.shape[0], chunk)])


@torch.no_grad()
def brute_first_hit(field, o, d, dt=DT):
    """First sign change of f along each ray, by dense sampling then bisection.

    Every test field lies inside the unit ball (checked by the caller), so only the part of
    each ray inside the ball is sampled: a chord of length <= 2.
    """
    b = (o * d).sum(-1)
    disc = b * b - ((o * o).sum(-1) - 1.0)
    t = torch.full_like(b, math.inf)
    live = disc > 0
    if not live.any():
        return t
    o, d = o[live], d[live]
    t0 = (-b[live] - disc[live].sqrt()).clamp(min=0)
    ts = t0[:, None] + torch.arange(0.0, 2.0 + dt, dt, dtype=D)[None, :]
    n, s = ts.shape
    f = _eval(field, (o[:, None, :] + ts[..., None] * d[:, None, :]).reshape(-1, 3)).reshape(n, s)
    rows = torch.arange(n)
    exact = f == 0
    change = (f[:, :-1] > 0) != (f[:, 1:] > 0)
    cond = exact[:, :-1] | change
    has = cond.any(1)
    i = cond.int().argmax(1)
    lo, hi = ts[rows, i], ts[rows, i + 1]
    flo = f[rows, i]
    zero_at_lo = flo == 0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        fm = field(o + mid[:, None] * d)
        same = (fm > 0) == (flo > 0)
        lo = torch.where(same, mid, lo)
        hi = torch.where(same, hi, mid)
    hit_t = torch.where(zero_at_lo, ts[rows, i], 0.5 * (lo + hi))
    t[live] = torch.where(has, hit_t, torch.full_like(hit_t, math.inf))
    return t


def assert_inside_unit_ball(field):
    # A 1-Lipschitz-ish field positive with margin on the sphere r = 1 and beyond.
    p = _unit(torch.randn(4000, 3, generator=_gen(0), dtype=D))
    with torch.no_grad():
        assert (field(p) > 0).all() and (field(1.5 * p) > 0).all()


@torch.no_grad()
def _grazing(field, o, d, t, dt=DT):
    """True where t is a root whose negative chord is shorter than dt (sampling can miss it)."""
    if not torch.isfinite(t):
        return False
    if abs(field((o + t * d)[None]).item()) > 1e-6:
        return False
    ts = t + torch.linspace(-2 * dt, 2 * dt, 4001, dtype=D)
    ts = ts[ts >= 0]
    f = field(o[None] + ts[:, None] * d[None])
    if f[0] < 0 or f[-1] < 0:
        return False
    return (f < 0).sum().item() * (4 * dt / 4000) < dt


def assert_intersect_matches(field, o, d, tol=1e-4):
    t_an = field.intersect(o, d).detach()
    assert t_an.shape == (o.shape[0],)
    assert not torch.isnan(t_an).any()
    t_bf = brute_first_hit(field, o, d)
    both_inf = torch.isinf(t_an) & torch.isinf(t_bf)
    close = both_inf | ((t_an - t_bf).abs() < tol)
    bad = []
    n_grazing = 0
    for k in torch.nonzero(~close).flatten().tolist():
        # Brute force can only miss a hit (a chord shorter than its step), never invent one.
        if t_an[k] < t_bf[k] and _grazing(field, o[k], d[k], t_an[k]):
            n_grazing += 1
        else:
            bad.append((k, t_an[k].item(), t_bf[k].item()))
    assert not bad, f"intersect disagrees with brute force (idx, analytic, brute): {bad[:5]}"
    assert n_grazing <= max(2, o.shape[0] // 50)
    return t_an, t_bf


def make_rays(field, seed, n_aim=60, n_rand=30, n_in=30):
    g = _gen(seed)
    o_out = 2.5 * _unit(torch.randn(n_aim + n_rand, 3, generator=g, dtype=D))
    target = torch.rand(n_aim, 3, generator=g, dtype=D) * 1.8 - 0.9
    d_aim = _unit(target - o_out[:n_aim])
    d_rand = _unit(torch.randn(n_rand, 3, generator=g, dtype=D))
    cand = torch.rand(50_000, 3, generator=g, dtype=D) * 2 - 1
    with torch.no_grad():
        inside = cand[field(cand) < -1e-4][:n_in]
    d_in = _unit(torch.randn(inside.shape[0], 3, generator=g, dtype=D))
    o = torch.cat([o_out, inside])
    d = torch.cat([d_aim, d_rand, d_in])
    return o, d, inside.shape[0]


def _fields_with_intersect():
    return {
        "sphere": lambda: Sphere(0.5, (0.1, -0.05, 0.2)),
        "box": lambda: Box((0.4, 0.25, 0.3), (0.05, 0.1, -0.1)),
        "plate": lambda: Plate(0.02, (0.5, 0.3), (0.0, 0.1, 0.0), normal_axis=1),
        "union_overlap": lambda: Union(Sphere(0.35, (0.2, 0.0, 0.0)), Box((0.3, 0.2, 0.2), (-0.2, 0.05, 0.0)),
                                       Sphere(0.25, (-0.45, 0.1, 0.1))),
        "transformed_box": lambda: Transformed(Box((0.4, 0.3, 0.2)), _rotation(1), (0.1, -0.2, 0.05), 0.8),
        "transformed_union": lambda: Transformed(Union(Sphere(0.4), Box((0.5, 0.1, 0.1))), _rotation(2),
                                                 (0.0, 0.1, 0.0), 1.2),
        "scaled_over": lambda: Scaled(Sphere(0.6), 3.0),
        "scaled_under": lambda: Scaled(Box((0.5, 0.3, 0.4)), 0.3),
        "clamped": lambda: Clamped(Box((0.5, 0.3, 0.4)), 0.05),
        "chair": lambda: chair(),
        "chair_arms": lambda: chair(arms=True),
    }


@pytest.mark.parametrize("name", list(_fields_with_intersect()))
def test_intersect_matches_brute_force(name):
    field = _fields_with_intersect()[name]().to(D)
    assert_inside_unit_ball(field)
    o, d, n_in = make_rays(field, seed=zlib.crc32(name.encode()) % 1000)
    assert n_in >= 10  # rays starting inside really are exercised
    t_an, _ = assert_intersect_matches(field, o, d)
    assert torch.isinf(t_an).any() and torch.isfinite(t_an).any()  # both hits and misses occur
    assert torch.isfinite(t_an[-n_in:]).all()  # every ray from inside exits


def test_box_intersect_zero_direction_components():
    box = Box((0.4, 0.25, 0.3), (0.05, -0.1, 0.0)).to(D)
    assert_inside_unit_ball(box)
    g = _gen(7)
    axes = torch.eye(3, dtype=D)
    dirs = [axes, -axes, _unit(torch.tensor([[1.0, 1.0, 0.0], [0.0, -1.0, 1.0], [1.0, 0.0, -1.0]], dtype=D))]
    dirs = torch.cat(dirs)
    o = torch.rand(25, 3, generator=g, dtype=D) * 2.4 - 1.2
    o = o.repeat_interleave(dirs.shape[0], 0)
    d = dirs.repeat(25, 1)
    assert_intersect_matches(box, o, d)

    # Origins exactly on a slab plane with the ray parallel to it: 0 * inf must not appear.
    b = Box((0.4, 0.25, 0.3)).to(D)
    o = torch.tensor([[0.4, 0.0, -2.0], [0.4, 0.5, -2.0], [-0.4, 0.25, 2.0], [0.0, 0.0, 0.0]], dtype=D)
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]], dtype=D)
    t = b.intersect(o, d)
    torch.testing.assert_close(t, torch.tensor([1.7, math.inf, 1.7, 0.25], dtype=D))


def test_union_exit_through_overlap_chain():
    spheres = [Sphere(0.3, (-0.4, 0.0, 0.0)), Sphere(0.3, (0.0, 0.0, 0.0)), Sphere(0.3, (0.4, 0.0, 0.0))]
    o = torch.tensor([[-0.5, 0.0, 0.0], [-2.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    want = torch.tensor([1.2, 1.3, 1.2])
    for order in (spheres, spheres[::-1]):
        torch.testing.assert_close(Union(*order).intersect(o, d), want)


# ---------------------------------------------------------------- ray_sphere

def test_ray_sphere_cases():
    o = torch.tensor([[-2.0, 0.9, 0.0],   # miss
                      [-2.0, 0.5, 0.0],   # tangent
                      [0.1, 0.0, 0.0],    # inside
                      [2.0, 0.0, 0.0],    # sphere behind the origin
                      [-2.0, 0.0, 0.0]])  # through the centre
    d = torch.tensor([[1.0, 0.0, 0.0]] * 5)
    r = torch.tensor(0.5, requires_grad=True)
    tn, tf, hit = ray_sphere(o, d, r)
    assert hit.tolist() == [False, True, True, False, True]
    assert torch.isinf(tn[[0, 3]]).all() and torch.isinf(tf[[0, 3]]).all()
    torch.testing.assert_close(tn[1], torch.tensor(2.0))
    torch.testing.assert_close(tf[1], torch.tensor(2.0))
    torch.testing.assert_close(tn[2], torch.tensor(-0.6))
    torch.testing.assert_close(tf[2], torch.tensor(0.4))
    torch.testing.assert_close(torch.stack([tn[4], tf[4]]), torch.tensor([1.5, 2.5]))
    # Misses and the tangent must not poison the hits' gradients: d(chord)/dr = 2r/sqrt(disc)
    # is 2 for rays 2 and 4; the tangent contributes 0 (its derivative is really unbounded).
    torch.where(hit, tf - tn, torch.zeros_like(tn)).sum().backward()
    torch.testing.assert_close(r.grad, torch.tensor(4.0))

    c = torch.tensor([1.0, 2.0, 3.0])
    tn2, tf2, hit2 = ray_sphere(o[[2, 4]] + c, d[[2, 4]], 0.5, c)
    torch.testing.assert_close(tn2, tn[[2, 4]].detach())
    assert hit2.all()


# ---------------------------------------------------------------- SDF exactness

def _grad_points(field, pts):
    pts = pts.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(field(pts).sum(), pts)
    return g


@pytest.mark.parametrize("make", [
    lambda: Sphere(0.5, (0.1, 0.2, -0.1)),
    lambda: Box((0.4, 0.25, 0.3), (0.05, 0.0, 0.1)),
    lambda: RoundedBox((0.4, 0.3, 0.35), 0.08),
    lambda: Torus(0.5, 0.15, (0.0, 0.1, 0.0)),
    lambda: Capsule((-0.3, 0.0, 0.1), (0.3, 0.2, -0.1), 0.15),
    lambda: Transformed(Box((0.4, 0.25, 0.3)), _rotation(3), (0.1, 0.0, 0.2), 0.7),
])
def test_unit_gradient(make):
    field = make().to(D)
    pts = torch.rand(4000, 3, generator=_gen(11), dtype=D) * 2.4 - 1.2
    g = _grad_points(field, pts)
    torch.testing.assert_close(g.norm(dim=-1), torch.ones(4000, dtype=D), atol=1e-9, rtol=0)


def _grid_face_points(half, center, spacing):
    """Regular grids on the 6 faces of an axis-aligned box."""
    out = []
    for ax in range(3):
        u, v = [a for a in range(3) if a != ax]
        gu = torch.linspace(-half[u], half[u], int(2 * half[u] / spacing) + 1, dtype=D)
        gv = torch.linspace(-half[v], half[v], int(2 * half[v] / spacing) + 1, dtype=D)
        uu, vv = torch.meshgrid(gu, gv, indexing="ij")
        for sgn in (-1.0, 1.0):
            p = torch.zeros(uu.numel(), 3, dtype=D)
            p[:, u], p[:, v], p[:, ax] = uu.flatten(), vv.flatten(), sgn * half[ax]
            out.append(p)
    return torch.cat(out) + torch.tensor(center, dtype=D)


def _sampled_sdf(queries, surface, inside):
    dist = torch.cdist(queries, surface).min(1).values
    return torch.where(inside, -dist, dist)


def _queries(seed, n=40):
    return torch.rand(n, 3, generator=_gen(seed), dtype=D) * 2 - 1


def _check_against_samples(f, truth, tol, one_sided=True):
    assert (torch.sign(f) == torch.sign(truth)).all()
    if one_sided:
        # Sampled distances over-estimate by at most the sampling gap, never under-estimate.
        err = truth.abs() - f.abs()
        assert (err > -1e-9).all() and (err < tol).all(), err.abs().max()
    else:
        assert ((truth - f).abs() < tol).all(), (truth - f).abs().max()


def test_box_sdf_equals_distance_to_sampled_surface():
    half, center = (0.4, 0.25, 0.3), (0.05, -0.1, 0.1)
    box = Box(half, center).to(D)
    surf = _grid_face_points(half, center, 0.004)
    q = _queries(21)
    inside = ((q - torch.tensor(center, dtype=D)).abs() < torch.tensor(half, dtype=D)).all(-1)
    assert inside.any() and (~inside).any()
    with torch.no_grad():
        _check_against_samples(box(q), _sampled_sdf(q, surf, inside), 0.004)


def test_sphere_sdf_equals_distance_to_sampled_surface():
    r, c = 0.5, torch.tensor([0.1, 0.2, -0.1], dtype=D)
    n = 200_000
    i = torch.arange(n, dtype=D) + 0.5
    phi, z = i * math.pi * (3 - math.sqrt(5)), 1 - 2 * i / n  # Fibonacci sphere
    rho = torch.sqrt(1 - z * z)
    surf = r * torch.stack([rho * torch.cos(phi), z, rho * torch.sin(phi)], -1) + c
    q = _queries(22)
    inside = (q - c).norm(dim=-1) < r
    with torch.no_grad():
        _check_against_samples(Sphere(r, c).to(D)(q), _sampled_sdf(q, surf, inside), 0.004)


def test_torus_capsule_roundedbox_against_sampled_surfaces():
    g = _gen(23)
    q = _queries(24, 30)
    # Torus: parametric surface around the y axis.
    R, r = 0.5, 0.15
    u, v = torch.rand(2, 300_000, generator=g, dtype=D) * 2 * math.pi
    surf = torch.stack([(R + r * v.cos()) * u.cos(), r * v.sin(), (R + r * v.cos()) * u.sin()], -1)
    ring = torch.stack([q[:, [0, 2]].norm(dim=-1) - R, q[:, 1]], -1).norm(dim=-1)
    with torch.no_grad():
        _check_against_samples(Torus(R, r).to(D)(q), _sampled_sdf(q, surf, ring < r), 0.006)

    # Capsule: cylinder side plus two hemispherical caps.
    a, b, rc = torch.tensor([-0.3, 0.0, 0.1], dtype=D), torch.tensor([0.3, 0.2, -0.1], dtype=D), 0.2
    axis = _unit(b - a)
    n = _unit(torch.randn(300_000, 3, generator=g, dtype=D))
    side = n - (n @ axis)[:, None] * axis
    s = torch.rand(300_000, 1, generator=g, dtype=D)
    surf = torch.cat([a + s * (b - a) + rc * _unit(side),
                      a + rc * n[(n @ axis) <= 0], b + rc * n[(n @ axis) >= 0]])
    seg = torch.linspace(0, 1, 20001, dtype=D)[:, None] * (b - a) + a
    inside = torch.cdist(q, seg).min(1).values < rc
    with torch.no_grad():
        _check_against_samples(Capsule(a, b, rc).to(D)(q), _sampled_sdf(q, surf, inside), 0.008)

    # Rounded box = inner box (+) ball, so its SDF is the inner box's sampled SDF minus r.
    half, rr = (0.4, 0.3, 0.35), 0.08
    inner = tuple(h - rr for h in half)
    surf = _grid_face_points(inner, (0.0, 0.0, 0.0), 0.004)
    inside_inner = (q.abs() < torch.tensor(inner, dtype=D)).all(-1)
    truth = _sampled_sdf(q, surf, inside_inner) - rr
    with torch.no_grad():
        _check_against_samples(RoundedBox(half, rr).to(D)(q), truth, 0.004, one_sided=False)


# ---------------------------------------------------------------- transforms and combinators

def test_transformed_matches_child_in_local_frame():
    child = Box((0.4, 0.25, 0.3), (0.1, 0.0, 0.0)).to(D)
    R, t, s = _rotation(5), torch.tensor([0.2, -0.1, 0.3], dtype=D), 0.6
    tf = Transformed(child, R, t, s).to(D)
    x_local = torch.rand(500, 3, generator=_gen(6), dtype=D) * 2 - 1
    x_world = s * x_local @ R.T + t
    with torch.no_grad():
        torch.testing.assert_close(tf(x_world), s * child(x_local))
        # Ray hits map back: world hit point equals the placed local hit point.
        o_l, d_l, _ = make_rays(child, seed=9)
        t_l = child.intersect(o_l, d_l)
        t_w = tf.intersect(s * o_l @ R.T + t, d_l @ R.T)
        torch.testing.assert_close(t_w, s * t_l)
    assert "R" in dict(tf.named_buffers()) and "t" in dict(tf.named_parameters())


def test_transformed_rejects_non_rotation():
    with pytest.raises(ValueError):
        Transformed(Sphere(), torch.diag(torch.tensor([1.0, 2.0, 1.0])))


def test_combinators_values_and_submodules():
    a, b = Sphere(0.5), Box((0.3, 0.3, 0.3), (0.4, 0.0, 0.0))
    p = torch.rand(300, 3, generator=_gen(8)) * 2 - 1
    with torch.no_grad():
        fa, fb = a(p), b(p)
        torch.testing.assert_close(Union(a, b)(p), torch.minimum(fa, fb))
        torch.testing.assert_close(Intersection(a, b)(p), torch.maximum(fa, fb))
        torch.testing.assert_close(Difference(a, b)(p), torch.maximum(fa, -fb))
        torch.testing.assert_close(Scaled(a, 2.5)(p), 2.5 * fa)
        torch.testing.assert_close(Clamped(a, 0.1)(p), fa.clamp(-0.1, 0.1))
    u = Union(a, b)
    assert {id(x) for x in u.parameters()} == {id(x) for x in [*a.parameters(), *b.parameters()]}
    with pytest.raises(NotImplementedError):
        Intersection(a, b).intersect(p[:2], _unit(p[:2]))
    # Difference keeps the part of a outside b.
    assert Difference(a, b)(torch.tensor([[0.3, 0.0, 0.0]])).item() > 0
    assert Difference(a, b)(torch.tensor([[-0.3, 0.0, 0.0]])).item() < 0


def test_clamped_gradient_reaches_limit():
    c = Clamped(Sphere(0.5), 0.1)
    c(torch.tensor([[2.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.55, 0.0, 0.0]])).sum().backward()
    torch.testing.assert_close(c.limit.grad, torch.tensor(0.0))  # +1 (outside) -1 (inside)
    torch.testing.assert_close(c.field.radius.grad, torch.tensor(-1.0))  # only the unclamped point


def test_plate_is_thin_box():
    plate = Plate(0.02, (0.5, 0.3), (0.0, 0.1, 0.0), normal_axis=1)
    assert isinstance(plate, Box)
    box = Box((0.5, 0.01, 0.3), (0.0, 0.1, 0.0))
    p = torch.rand(500, 3, generator=_gen(10)) * 2 - 1
    torch.testing.assert_close(plate(p), box(p))
    plate(torch.tensor([[0.0, 0.5, 0.0]])).sum().backward()
    torch.testing.assert_close(plate.thickness.grad, torch.tensor(-0.5))
    assert set(dict(plate.named_parameters())) == {"thickness", "half_extent", "center"}


def test_float64_forward_and_constant():
    for f in (Sphere(), Box(), RoundedBox(), Torus(), Capsule(), Plate(), Constant(0.3)):
        assert f(torch.zeros(4, 3, dtype=D)).dtype == D
    c = Constant(1.0)
    o = torch.randn(5, 3)
    t = c.intersect(o, _unit(torch.randn(5, 3)))
    assert torch.isinf(t).all() and (t > 0).all()
    pts = torch.randn(7, 3, requires_grad=True)
    out = c(pts)
    assert out.shape == (7,)
    out.sum().backward()
    torch.testing.assert_close(c.value.grad, torch.tensor(7.0))
    torch.testing.assert_close(pts.grad, torch.zeros(7, 3))
    with pytest.raises(NotImplementedError):
        Constant(-1.0).intersect(o, o)


# ---------------------------------------------------------------- parameter gradients

def _gradcheck_param(field, name, value, pts):
    def fn(v):
        return functional_call(field, {name: v}, (pts,))
    assert torch.autograd.gradcheck(fn, (value.detach().clone().to(D).requires_grad_(True),))


def test_gradcheck_parameters():
    pts = torch.rand(20, 3, generator=_gen(12), dtype=D) * 2 - 1
    s = Sphere(0.5, (0.1, 0.0, -0.1))
    _gradcheck_param(s, "radius", s.radius, pts)
    _gradcheck_param(s, "center", s.center, pts)
    b = Box((0.4, 0.25, 0.3), (0.0, 0.1, 0.0))
    _gradcheck_param(b, "half_size", b.half_size, pts)
    tf = Transformed(Box((0.4, 0.25, 0.3)), _rotation(4), (0.1, 0.0, 0.0), 0.8)
    _gradcheck_param(tf, "t", tf.t, pts)
    _gradcheck_param(tf, "scale", tf.scale, pts)
    # Closed-form hits are differentiable too (rays chosen to hit).
    o = torch.tensor([[-2.0, 0.1, 0.05], [0.0, -2.0, 0.2], [0.05, 0.0, 0.0]], dtype=D)
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=D)
    assert torch.autograd.gradcheck(
        lambda r: _with(s, radius=r).intersect(o, d), (torch.tensor(0.5, dtype=D, requires_grad=True),))
    assert torch.autograd.gradcheck(
        lambda h: _with(b, half_size=h).intersect(o, d),
        (torch.tensor([0.4, 0.25, 0.3], dtype=D, requires_grad=True),))


def _with(module, **tensors):
    """A copy of an analytic field whose parameters are replaced by the given tensors."""
    m = copy.deepcopy(module)
    for k, v in tensors.items():
        del m._parameters[k]
        setattr(m, k, v)
    return m


# ---------------------------------------------------------------- chair

@pytest.mark.parametrize("arms", [False, True])
def test_chair_shape(arms):
    c = chair(arms=arms)
    assert isinstance(c, Union) and all(isinstance(f, Box) for f in c.fields)
    assert len(c.fields) == (10 if arms else 6)
    g = torch.linspace(-1.0, 1.0, 65)
    pts = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    with torch.no_grad():
        f = c(pts)
    spacing = 0.03125
    near = f.abs() < spacing
    solid = f < 0
    assert near.sum() > 1000
    assert pts[near].norm(dim=-1).max() < 0.9
    assert pts[solid].norm(dim=-1).max() < 0.9
    lo, hi = pts[near].min(0).values, pts[near].max(0).values
    assert hi[1] - lo[1] > 1.0  # tall: legs below the seat, backrest above

    def sdf(*p):
        return c(torch.tensor([p])).item()

    assert sdf(0.0, -0.03, 0.0) < 0  # seat
    assert sdf(0.0, 0.3, -0.27) < 0 and sdf(0.0, 0.3, 0.27) > 0  # backrest at -z, faces +z
    assert sdf(0.27, -0.4, 0.27) < 0  # a leg
    # Legs are separate posts: gaps between neighbouring legs are empty.
    assert sdf(0.0, -0.4, 0.27) > 0.1
    assert sdf(0.27, -0.4, 0.0) > 0.1
    assert sdf(0.0, -0.4, 0.0) > 0.1
    if arms:
        assert sdf(0.27, 0.22, 0.0) < 0 and sdf(0.0, 0.22, 0.0) > 0


def test_base_class():
    assert issubclass(Sphere, Field) and issubclass(Union, Field)
    with pytest.raises(NotImplementedError):
        RoundedBox().intersect(torch.zeros(1, 3), torch.tensor([[1.0, 0.0, 0.0]]))
