"""Losses on rendered outputs against values computed by hand and closed-form geometry."""
import math

import pytest
import torch

import dist_core as dc
from dist_core import analytic as A
from dist_core import losses
from helpers import boundary_band, front_camera, truth

SIZE = (32, 40)
H, W = SIZE


def cfg(**kw):
    return dc.TracerConfig.preset("dist", **kw)


def cam_at(z=2.5, f=48.0, size=SIZE):
    h, w = size
    return dc.Camera.look_at([0.0, 0.0, z], [0, 0, 0], [0, 1, 0], (f, f, w / 2, h / 2), size)


def interior(hit, margin=2):
    return hit & ~torch.nn.functional.max_pool2d((~hit).float()[:, None], 2 * margin + 1, 1, margin)[:, 0].bool()


# ---- depth ------------------------------------------------------------------------------------

def test_depth_loss_is_zero_for_the_rendered_depth():
    sphere = A.Sphere(0.5)
    out = dc.render(sphere, front_camera(SIZE, B=2), cfg())
    loss = losses.depth_loss(out, out.depth.detach())
    assert loss.item() == 0.0
    loss.backward()
    assert sphere.radius.grad.abs() < 1e-6


@pytest.mark.parametrize("kind", ["l1", "l2"])
def test_depth_loss_is_the_mean_difference_over_hit_and_observed_pixels(kind):
    sphere = A.Sphere(0.5)
    out = dc.render(sphere, front_camera(SIZE, B=2), cfg())
    hit = out.hit
    i = torch.arange(H)[:, None].expand(H, W)
    j = torch.arange(W)[None, :].expand(H, W)
    far = ((i + j) % 2 == 0).expand_as(hit)  # checkerboard: +0.1 on one colour, -0.05 on the other
    obs = out.depth.detach() + torch.where(far, 0.1, -0.05)
    obs[~hit] = 1.7  # observed where the render missed: ignored
    missing0 = hit & (j % 7 == 0)
    missingnan = hit & (i % 5 == 0) & ~missing0
    obs[missing0] = 0.0
    obs[missingnan] = float("nan")
    used = hit & ~missing0 & ~missingnan
    n_far, n_near = int((used & far).sum()), int((used & ~far).sum())
    assert n_far > 50 and n_near > 50
    p = 1 if kind == "l1" else 2
    want = (n_far * 0.1 ** p + n_near * 0.05 ** p) / (n_far + n_near)
    loss = losses.depth_loss(out, obs, kind=kind)
    assert abs(loss.item() - want) < 1e-5 * max(want, 1e-2) * 10
    loss.backward()
    assert torch.isfinite(sphere.radius.grad)  # NaN observations do not leak into the gradient


def test_depth_loss_ignores_zero_and_nan_observations():
    sphere = A.Sphere(0.5)
    out = dc.render(sphere, front_camera(SIZE), cfg())
    obs = out.depth.detach() + 0.03
    ref = losses.depth_loss(out, obs).item()
    junk = obs.clone()
    junk[~out.hit] = float("nan")
    holes = torch.rand(junk.shape) < 0.3
    junk[holes & out.hit] = 0.0
    junk[(torch.rand(junk.shape) < 0.2) & out.hit & ~holes] = float("nan")
    loss = losses.depth_loss(out, junk)
    assert abs(loss.item() - ref) < 1e-5 and abs(ref - 0.03) < 1e-5
    loss.backward()
    assert torch.isfinite(sphere.radius.grad) and sphere.radius.grad > 0


def test_depth_loss_with_nothing_observed_is_zero_and_differentiable():
    for obs in (torch.zeros(1, H, W), torch.full((1, H, W), float("nan"))):
        sphere = A.Sphere(0.5)
        out = dc.render(sphere, front_camera(SIZE), cfg())
        loss = losses.depth_loss(out, obs)
        assert loss.item() == 0.0 and loss.requires_grad
        loss.backward()
        assert sphere.radius.grad == 0


def test_depth_loss_sparse_observations():
    sphere = A.Sphere(0.5)
    out = dc.render(sphere, front_camera(SIZE), cfg())
    idx = out.hit.reshape(-1).nonzero()[:, 0]
    pick = idx[torch.randperm(idx.numel())[:20]]
    obs = torch.zeros(H * W)
    offsets = torch.linspace(-0.1, 0.2, 20)
    obs[pick] = out.depth.detach().reshape(-1)[pick] + offsets
    loss = losses.depth_loss(out, obs.reshape(1, H, W))
    assert abs(loss.item() - offsets.abs().mean().item()) < 1e-5
    loss.backward()
    assert torch.isfinite(sphere.radius.grad) and sphere.radius.grad != 0


def test_depth_loss_at_pixel_coordinates():
    # Sparse depth rendered at uv [B, N] (a depth sensor's samples), compared to the closed form.
    sphere = A.Sphere(0.5)
    cam = front_camera(SIZE)
    uv = torch.rand(1, 20, 2) * 12 + torch.tensor([W / 2 - 6, H / 2 - 6])  # inside the silhouette
    o, d, dz = cam.rays(uv)
    z_true = sphere.intersect(o[0].double(), d[0].double()).float()[None] * dz
    assert torch.isfinite(z_true).all()
    out = dc.render(sphere, cam, cfg(), uv=uv)
    assert out.depth.shape == (1, 20) and out.hit.all()
    assert losses.depth_loss(out, z_true).item() < 1e-4
    loss = losses.depth_loss(out, z_true + 0.05)
    assert abs(loss.item() - 0.05) < 1e-4
    loss.backward()
    assert sphere.radius.grad > 0


@pytest.mark.parametrize("gradient", ["dist", "implicit"])
def test_depth_loss_gradient_moves_the_surface_toward_the_observation(gradient):
    cam = front_camera(SIZE)
    with torch.no_grad():
        d0 = dc.render(A.Sphere(0.5), cam, cfg()).depth
        m = interior(d0 > 0)
    for shift, sign in ((0.1, 1), (-0.1, -1)):
        sphere = A.Sphere(0.5)
        obs = torch.where(m, d0 + shift, torch.zeros_like(d0))
        losses.depth_loss(dc.render(sphere, cam, cfg(gradient=gradient)), obs).backward()
        # Observed farther than rendered: shrinking the sphere (moving its surface away) helps.
        assert sphere.radius.grad * sign > 0, (shift, sphere.radius.grad)


def test_depth_loss_gradient_matches_finite_differences():
    cam = front_camera(SIZE)
    with torch.no_grad():
        d0 = dc.render(A.Sphere(0.5), cam, cfg()).depth
    m = interior(d0 > 0, margin=3)
    obs = torch.where(m, d0 + 0.1 + 0.05 * torch.rand_like(d0), torch.zeros_like(d0))
    sphere = A.Sphere(0.5)
    losses.depth_loss(dc.render(sphere, cam, cfg(gradient="implicit")), obs).backward()

    def L(r):
        with torch.no_grad():
            out = dc.render(A.Sphere(r), cam, dc.TracerConfig.preset("reference"))
        assert out.hit[m].all()
        return losses.depth_loss(out, obs).double().item()

    h = 1e-3
    fd = (L(0.5 + h) - L(0.5 - h)) / (2 * h)
    assert fd > 0
    assert abs(sphere.radius.grad.item() - fd) / fd < 2e-2


# ---- silhouette -------------------------------------------------------------------------------

def test_silhouette_loss_is_zero_when_the_mask_is_the_render():
    sphere = A.Sphere(0.5)
    out = dc.render(sphere, front_camera(SIZE, B=2), cfg())
    assert out.hit.any() and (~out.hit).any()
    loss = losses.silhouette_loss(out, out.hit.clone())
    assert loss.item() == 0.0
    loss.backward()
    assert sphere.radius.grad == 0
    # A float mask is accepted too.
    assert losses.silhouette_loss(out, out.hit.float()).item() == 0.0


def test_silhouette_loss_on_hit_background_pixels_is_the_margin():
    sphere = A.Sphere(0.5)
    out = dc.render(sphere, front_camera(SIZE), cfg())
    mask = out.hit.clone()
    flip = interior(out.hit) & (torch.rand(mask.shape) < 0.5)
    mask[flip] = False
    n = int(flip.sum())
    assert n > 20
    for margin in (1e-2, 0.05):
        loss = losses.silhouette_loss(out, mask, margin=margin)
        # Hits have f ~ 0 (|f| < threshold), so each flipped pixel costs the margin.
        assert abs(loss.item() - margin * n / (H * W)) < 1e-4 * n / (H * W)


def test_silhouette_loss_on_missed_object_pixels_is_the_ray_distance_to_the_surface():
    sphere = A.Sphere(0.3)
    cam = cam_at(2.5, f=80.0)  # narrow view: every ray enters the bounding sphere
    out = dc.render(sphere, cam, cfg())
    o, d, _ = cam.rays()
    line = torch.linalg.cross(o, d, dim=-1).norm(dim=-1).reshape(1, H, W)  # distance of the ray from the centre
    mask = torch.ones(1, H, W, dtype=torch.bool)
    miss = ~out.hit
    assert miss.sum() > 100
    lo = (line - 0.3)[miss].sum().item() / (H * W)
    loss = losses.silhouette_loss(out, mask).item()
    # Marching samples the smooth minimum of f along the ray at finite steps: never below it,
    # above it by well under 1e-2 per pixel.
    assert lo - 1e-5 <= loss <= lo + 1e-2 * miss.sum().item() / (H * W)


def test_silhouette_miss_weight_scales_the_missed_pixels_only():
    sphere = A.Sphere(0.5)
    out = dc.render(sphere, front_camera(SIZE), cfg())
    miss, false_hit = out.hit.clone(), out.hit.clone()
    ring = ~out.hit & interior(~out.hit)  # background pixels the target claims: misses
    miss[ring] = True
    false_hit[interior(out.hit)] = False  # object pixels the target drops: false hits
    assert ring.sum() > 20 and (out.hit & ~false_hit).sum() > 20
    for mask in (miss, false_hit):
        base = losses.silhouette_loss(out, mask)
        (g1,) = torch.autograd.grad(base, sphere.radius, retain_graph=True)
        heavy = losses.silhouette_loss(out, mask, miss_weight=3.0)
        (g3,) = torch.autograd.grad(heavy, sphere.radius, retain_graph=True)
        k = 3.0 if mask is miss else 1.0  # false hits keep their weight
        assert base > 0 and torch.allclose(heavy, k * base) and torch.allclose(g3, k * g1)


def test_silhouette_loss_weights_pixels():
    """A pixel of weight 0 (False) adds nothing, whichever way it is wrong; the others keep
    their cost (the loss stays a mean over all pixels), scaled by their weight."""
    sphere = A.Sphere(0.5)
    out = dc.render(sphere, front_camera(SIZE), cfg())
    mask = out.hit.clone()
    drop, claim = interior(out.hit), ~out.hit & interior(~out.hit)
    mask[drop], mask[claim] = False, True  # false hits and misses
    wrong = drop | claim
    assert drop.sum() > 20 and claim.sum() > 20
    full = losses.silhouette_loss(out, mask)
    assert full > 0
    assert losses.silhouette_loss(out, mask, weight=~wrong).item() == 0.0
    only_misses = losses.silhouette_loss(out, mask, weight=~drop)
    assert torch.allclose(only_misses, losses.silhouette_loss(out, mask | drop))
    assert torch.allclose(losses.silhouette_loss(out, mask, weight=torch.full(mask.shape, 2.5)), 2.5 * full)
    loss = losses.silhouette_loss(out, mask, weight=~wrong)
    loss.backward()
    assert sphere.radius.grad == 0


@pytest.mark.parametrize("target_radius,sign", [(0.6, -1), (0.4, 1)])
def test_silhouette_loss_gradient_moves_toward_the_target(target_radius, sign):
    cam = front_camera(SIZE, B=2)
    with torch.no_grad():
        target = dc.render(A.Sphere(target_radius), cam, cfg()).hit
    sphere = A.Sphere(0.5)
    loss = losses.silhouette_loss(dc.render(sphere, cam, cfg()), target)
    loss.backward()
    assert loss > 0
    # Target bigger: the loss falls as the radius grows (negative gradient); smaller: the reverse.
    assert sphere.radius.grad * sign > 0


def test_silhouette_loss_empty_field_all_object_mask():
    empty = A.Constant(1.0)
    cam = cam_at(2.5, f=12.0)  # wide view: many rays never reach the bounding sphere
    out = dc.render(empty, cam, cfg())
    assert not out.hit.any()
    loss = losses.silhouette_loss(out, torch.ones(1, H, W, dtype=torch.bool))
    loss.backward()
    # f = 1 wherever the ray enters the unit bounding sphere; elsewhere f at the sphere point
    # nearest the ray plus the gap: 1 + (distance of the ray from the centre - 1).
    o, d, _ = cam.rays()
    line = torch.linalg.cross(o, d, dim=-1).norm(dim=-1)
    assert (line > 1).any()
    want = (1 + (line - 1).clamp_min(0)).mean().item()
    assert loss.item() > 1 and abs(loss.item() - want) < 1e-5
    assert torch.isfinite(empty.value.grad) and abs(empty.value.grad.item() - 1) < 1e-6


# ---- normals ----------------------------------------------------------------------------------

def test_normal_loss_is_zero_for_the_rendered_normals():
    sphere = A.Sphere(0.5)
    out = dc.render(sphere, front_camera(SIZE, B=2), cfg())
    assert losses.normal_loss(out, out.normal.detach()).item() < 1e-6


@pytest.mark.parametrize("gradient", ["dist", "implicit"])
def test_rendered_sphere_normals_match_the_closed_form(gradient):
    c = torch.tensor([0.1, -0.05, 0.08])
    r = 0.45
    sphere = A.Sphere(r, center=c)
    cams = front_camera(SIZE, B=2)
    t, _ = truth(sphere, cams)
    o, d, _ = cams.rays()
    x_true = (o + t.reshape(2, -1, 1) * d).reshape(2, H, W, 3)
    n_true = (x_true - c) / r
    for threshold, tol_all in ((5e-5, 3e-3), (1e-6, 1e-4)):
        out = dc.render(sphere, cams, cfg(gradient=gradient, threshold=threshold))
        both = out.hit & torch.isfinite(t)
        assert both.sum() > 300
        err = (out.normal - n_true).norm(dim=-1)
        away = both & ~boundary_band(both)
        assert err[away].max() < 1e-3
        # At grazing pixels the normal is grad f at the march's stopping point, which lies up to
        # threshold / (grad f . v) before the surface: 1.6e-3 at the default threshold.
        assert err[both].max() < tol_all
        assert (out.points[both] - x_true[both]).norm(dim=-1).max() < 1e-4
        assert (out.normal[~out.hit] == 0).all()


def test_normal_loss_against_a_constant_normal_by_hand():
    c = torch.tensor([0.05, 0.0, -0.1])
    r = 0.5
    sphere = A.Sphere(r, center=c)
    cams = front_camera(SIZE, B=2)
    out = dc.render(sphere, cams, cfg())
    t, _ = truth(sphere, cams)
    o, d, _ = cams.rays()
    n_true = ((o + t.reshape(2, -1, 1) * d).reshape(2, H, W, 3) - c) / r
    n0 = torch.nn.functional.normalize(torch.tensor([1.0, 2.0, 0.5]), dim=0)
    target = n0.expand(2, H, W, 3).clone()
    target[:, :, W // 2:] = 0  # no observed normal (norm < 0.5): ignored
    valid = torch.ones(2, H, W, dtype=torch.bool)
    valid[:, : H // 4] = False
    used = out.hit & torch.isfinite(t)
    assert torch.equal(used, out.hit)
    sel = used.clone()
    sel[:, :, W // 2:] = False
    want = (1 - (n_true[sel] * n0).sum(-1)).mean().item()
    loss = losses.normal_loss(out, target)
    assert abs(loss.item() - want) < 1e-3
    sel[:, : H // 4] = False
    want_v = (1 - (n_true[sel] * n0).sum(-1)).mean().item()
    loss_v = losses.normal_loss(out, target, valid)
    assert abs(loss_v.item() - want_v) < 1e-3 and abs(want_v - want) > 1e-2
    loss_v.backward()
    assert torch.isfinite(sphere.center.grad).all() and sphere.center.grad.abs().sum() > 0
    # The opposite normal everywhere: 1 - cos = 2.
    assert abs(losses.normal_loss(out, -out.normal.detach()).item() - 2) < 1e-5


def _normal_loss_setup():
    cams = cam_at(2.5)
    target = torch.nn.functional.normalize(torch.tensor([0.3, 0.2, 1.0]), dim=0).expand(1, H, W, 3)
    with torch.no_grad():
        hit = dc.render(A.Sphere(0.5, center=(0.05, 0.0, 0.0)), cams, cfg()).hit
    return cams, target, interior(hit, margin=3)


def test_normal_loss_gradient_is_finite_and_reaches_the_centre():
    cams, target, valid = _normal_loss_setup()
    sphere = A.Sphere(0.5, center=(0.05, 0.0, 0.0))
    loss = losses.normal_loss(dc.render(sphere, cams, cfg()), target, valid)
    assert loss > 1e-2
    loss.backward()
    g = sphere.center.grad
    assert torch.isfinite(g).all()
    # Tilting the target toward +x, +y: moving the sphere toward +x, +y turns the fixed points'
    # normals away from it (the sign of the lateral components, with or without hit-point motion).
    assert g[0] > 0 and g[1] > 0


def test_normal_loss_implicit_gradient_matches_finite_differences():
    cams, target, valid = _normal_loss_setup()
    sphere = A.Sphere(0.5, center=(0.05, 0.0, 0.0))
    losses.normal_loss(dc.render(sphere, cams, cfg(gradient="implicit")), target, valid).backward()
    zero = torch.zeros(())
    g = torch.cat([sphere.center.grad if sphere.center.grad is not None else torch.zeros(3),
                   (sphere.radius.grad if sphere.radius.grad is not None else zero).reshape(1)]).double()

    def L(c, r):
        with torch.no_grad():
            out = dc.render(A.Sphere(r, center=c), cams, dc.TracerConfig.preset("reference"))
        assert out.hit[valid].all()
        return losses.normal_loss(out, target, valid).double().item()

    h = 1e-3
    p0 = torch.tensor([0.05, 0.0, 0.0, 0.5], dtype=torch.float64)
    fd = torch.zeros(4, dtype=torch.float64)
    for k in range(4):
        e = torch.zeros(4, dtype=torch.float64)
        e[k] = h
        hi, lo = p0 + e, p0 - e
        fd[k] = (L(hi[:3].tolist(), hi[3].item()) - L(lo[:3].tolist(), lo[3].item())) / (2 * h)
    assert (g - fd).norm() / fd.norm() < 5e-2, (g, fd)


# ---- warp -------------------------------------------------------------------------------------

K_TEX = 5.0  # texture frequency: ~12 pixels per period at this image size


def colour(x):
    """A texture as a function of world position: one sinusoid per channel."""
    return 0.5 + 0.5 * torch.sin(K_TEX * x)


def two_views(angle=40.0, size=SIZE):
    h, w = size
    f = 1.2 * w
    a = math.radians(angle)
    c1 = dc.Camera.look_at([0.0, 0.0, 2.5], [0, 0, 0], [0, 1, 0], (f, f, w / 2, h / 2), size)
    c2 = dc.Camera.look_at([2.5 * math.sin(a), 0.3, 2.5 * math.cos(a)], [0, 0, 0], [0, 1, 0], (f, f, w / 2, h / 2), size)
    return c1, c2


WARP_CFG = dict(bound_radius=2.0)  # room for the occluder


def photograph(field, cam, r=0.5):
    """Render without grad and colour each pixel by the texture at its hit point.

    Background pixels get the texture at the point of the unit sphere of radius r nearest their
    ray, so the colour is continuous across the silhouette (bilinear samples there stay exact
    to first order instead of mixing in an arbitrary background colour).
    """
    with torch.no_grad():
        out = dc.render(field, cam, cfg(**WARP_CFG))
        o, d, _ = cam.rays()
        o, d = o.reshape(out.points.shape), d.reshape(out.points.shape)
        p = o - (o * d).sum(-1, keepdim=True) * d
        p = p / p.norm(dim=-1, keepdim=True) * r
        img = torch.where(out.hit[..., None], colour(out.points), colour(p))
    return out, img


def test_warp_loss_of_consistent_views_is_small_and_perturbations_raise_it():
    c1, c2 = two_views()
    sphere = A.Sphere(0.5)
    o1, img1 = photograph(sphere, c1)
    o2, img2 = photograph(sphere, c2)
    out1 = dc.render(sphere, c1, cfg(**WARP_CFG))
    base = losses.warp_loss(out1, c2, img1, img2, o2.depth)
    assert base.item() < 1e-2
    base.backward()
    assert torch.isfinite(sphere.radius.grad)
    # Swapping the images of the views (view 2's colours where view 1's are expected) is not consistent.
    swapped = losses.warp_loss(out1, c2, img2, img1, o2.depth)
    assert swapped > 3 * base
    # A wrong radius: the shape's depth in view 2 is re-rendered from the shape being fitted.
    prev = base.item()
    for r in (0.49, 0.47):
        s = A.Sphere(r)
        with torch.no_grad():
            d2 = dc.render(s, c2, cfg(**WARP_CFG)).depth
        loss = losses.warp_loss(dc.render(s, c1, cfg(**WARP_CFG)), c2, img1, img2, d2)
        assert loss.item() > prev
        prev = loss.item()
    assert prev > 5 * base.item()


def test_warp_loss_occlusion_test_excludes_points_hidden_in_view_two():
    a = math.radians(40.0)
    c1, c2 = two_views(40.0)
    sphere = A.Sphere(0.5)
    # A small sphere between camera 2 and the big one, outside camera 1's view.
    occluder = A.Sphere(0.15, center=(1.5 * math.sin(a), 0.2, 1.5 * math.cos(a)))
    scene = A.Union(A.Sphere(0.5), occluder)
    o1, img1 = photograph(sphere, c1)
    o1s, _ = photograph(scene, c1)
    assert torch.equal(o1.hit, o1s.hit)  # view 1 does not see the occluder
    o2, _ = photograph(sphere, c2)
    o2s, img2s = photograph(scene, c2)
    hidden = o2.hit & (o2s.depth < o2.depth - 0.05)
    assert hidden.sum() > 100  # the occluder hides a good part of the sphere in view 2
    out1 = dc.render(sphere, c1, cfg(**WARP_CFG))
    with_test = losses.warp_loss(out1, c2, img1, img2s, o2s.depth)
    no_test = losses.warp_loss(out1, c2, img1, img2s, o2s.depth, agree=1e9)
    no_test_unoccluded = losses.warp_loss(out1, c2, img1, photograph(sphere, c2)[1], o2.depth, agree=1e9)
    # Residual error: bilinear samples straddling the occluder's silhouette (~0.03 on those).
    assert with_test.item() < 2e-2
    assert no_test.item() > 0.1 and no_test > 8 * with_test
    assert no_test > 3 * no_test_unoccluded  # the occluder, not self-occlusion, is what the test removes
    with_test.backward()
    assert torch.isfinite(sphere.radius.grad)


def test_warp_loss_with_no_overlap_is_zero_and_differentiable():
    c1, _ = two_views()
    away = dc.Camera.look_at([0.0, 0.0, 2.5], [0, 0, 5.0], [0, 1, 0], c1.K[0], SIZE)
    sphere = A.Sphere(0.5)
    _, img1 = photograph(sphere, c1)
    o2, img2 = photograph(sphere, away)
    assert not o2.hit.any()
    loss = losses.warp_loss(dc.render(sphere, c1, cfg(**WARP_CFG)), away, img1, img2, o2.depth)
    assert loss.item() == 0.0
    loss.backward()
    assert sphere.radius.grad == 0


def test_sample_image_at_pixel_centres_is_exact():
    img = torch.rand(2, 5, 7, 3)
    uv = torch.stack(torch.meshgrid(torch.arange(7) + 0.5, torch.arange(5) + 0.5, indexing="xy"), -1).reshape(1, -1, 2).expand(2, -1, -1)
    for mode in ("bilinear", "nearest"):
        torch.testing.assert_close(losses.sample_image(img, uv, mode), img.reshape(2, -1, 3), atol=1e-6, rtol=0)
    # Halfway between two pixel centres: their mean.
    mid = losses.sample_image(img, torch.tensor([[[2.0, 1.5]]]).expand(2, 1, 2))
    torch.testing.assert_close(mid[:, 0], (img[:, 1, 1] + img[:, 1, 2]) / 2, atol=1e-6, rtol=0)


# ---- code prior -------------------------------------------------------------------------------

@pytest.mark.parametrize("sigma", [1.0, 0.1, 2.5])
def test_code_regularizer_by_hand(sigma):
    code = torch.randn(4, 64, requires_grad=True)
    vals = code.detach().reshape(-1).tolist()
    want = sum(v * v for v in vals) / len(vals) / sigma ** 2
    loss = losses.code_regularizer(code, sigma)
    assert abs(loss.item() - want) < 1e-5 * want
    loss.backward()
    torch.testing.assert_close(code.grad, 2 * code.detach() / code.numel() / sigma ** 2)


def test_warp_loss_on_sampled_pixels_equals_the_whole_image_version():
    """Colours given at uv-rendered pixels ([B, N, C]) give the loss of the full render."""
    c1, c2 = two_views()
    sphere = A.Sphere(0.5)
    o1, img1 = photograph(sphere, c1)
    o2, img2 = photograph(sphere, c2)
    full = losses.warp_loss(dc.render(sphere, c1, cfg(**WARP_CFG)), c2, img1, img2, o2.depth)
    H, W = c1.size
    uv = c1.pixel_grid().reshape(1, -1, 2)
    sampled = losses.warp_loss(dc.render(sphere, c1, cfg(**WARP_CFG), uv=uv), c2, img1.reshape(1, H * W, 3), img2, o2.depth)
    assert full.item() > 0
    assert abs(sampled.item() - full.item()) < 1e-3 * full.item() + 1e-7
