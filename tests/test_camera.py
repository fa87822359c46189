"""Cameras, rays, projections and exponential maps against independent truth.

Truth used here: ``torch.linalg.matrix_exp`` of the skew matrix for SO(3), the pinhole
equations written out by hand, finite differences of converged ("reference") renders.
"""
import math

import numpy as np
import pytest
import torch

import dist_core as dc
from dist_core import analytic as A
from helpers import front_camera, truth

D = torch.float64


def skew(w):
    """Hand-written hat operator: skew(w) @ x == cross(w, x)."""
    wx, wy, wz = w.unbind(-1)
    z = torch.zeros_like(wx)
    return torch.stack([z, -wz, wy, wz, z, -wx, -wy, wx, z], -1).reshape(*w.shape[:-1], 3, 3)


def expm(w):
    return torch.linalg.matrix_exp(skew(w))


def random_axes(n, dtype=D):
    return torch.nn.functional.normalize(torch.randn(n, 3, dtype=dtype), dim=-1)


def random_rotation(n=1, dtype=D):
    return expm(random_axes(n, dtype) * torch.rand(n, 1, dtype=dtype) * 3.0)


def pinhole(K, R, t, x):
    """Independent projection: x_c = R x + t, u = fx x/z + cx, v = fy y/z + cy."""
    xc = torch.einsum("bij,bnj->bni", R, x) + t[:, None]
    fx, fy, cx, cy = (K[:, k, None] for k in range(4))
    return torch.stack([fx * xc[..., 0] / xc[..., 2] + cx, fy * xc[..., 1] / xc[..., 2] + cy], -1), xc[..., 2]


def cam64(B=2, size=(32, 40)):
    H, W = size
    eyes = torch.tensor([[0.3, -0.2, 2.5], [1.8, 0.9, -1.2], [-1.0, 2.0, 0.5]], dtype=D)[:B]
    K = torch.tensor([[50.0, 55.0, 19.0, 17.0], [42.0, 40.0, 21.5, 15.5], [60.0, 60.0, 20.0, 16.0]], dtype=D)[:B]
    base = dc.Camera.look_at(eyes, [0.1, 0.0, -0.1], [0, 1, 0], K[0], size, dtype=D)
    return dc.Camera(K, base.R, base.t, size)


# ---- so3_exp / so3_log ----------------------------------------------------------------------

@pytest.mark.parametrize("angle", [0.0, 1e-8, 1e-5, 1e-3, 1.5e-3, 0.3, 1.0, 2.0, 3.1])
def test_so3_exp_matches_matrix_exp(angle):
    w = random_axes(16) * angle
    R = dc.so3_exp(w)
    torch.testing.assert_close(R, expm(w), atol=1e-13, rtol=0)
    eye = torch.eye(3, dtype=D).expand(16, 3, 3)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye, atol=1e-13, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(16, dtype=D), atol=1e-13, rtol=0)


def test_so3_exp_random_vectors_and_batch_shapes():
    w = torch.randn(4, 5, 3, dtype=D) * 1.5
    R = dc.so3_exp(w)
    assert R.shape == (4, 5, 3, 3)
    torch.testing.assert_close(R, expm(w), atol=1e-12, rtol=0)
    # Rotating by R is rotating about w by |w|: the axis is fixed.
    torch.testing.assert_close((R @ w[..., None])[..., 0], w, atol=1e-12, rtol=0)


def test_so3_exp_float32_is_accurate():
    w = torch.randn(64, 3, dtype=D)
    w[:16] *= 1e-3
    torch.testing.assert_close(dc.so3_exp(w.float()).double(), expm(w), atol=2e-6, rtol=0)


def test_so3_exp_gradient_at_zero_is_the_skew_generators():
    w0 = torch.zeros(3, dtype=D)
    J = torch.autograd.functional.jacobian(dc.so3_exp, w0)  # [3, 3, 3]: dR_ij / dw_k
    assert torch.isfinite(J).all()
    for k in range(3):
        e = torch.zeros(3, dtype=D)
        e[k] = 1.0
        torch.testing.assert_close(J[..., k], skew(e), atol=1e-15, rtol=0)
    # And at the float32 zero as well (the pose-optimisation starting point).
    J32 = torch.autograd.functional.jacobian(dc.so3_exp, torch.zeros(3))
    torch.testing.assert_close(J32.double(), J, atol=1e-7, rtol=0)


@pytest.mark.parametrize("angle", [1e-8, 1e-5, 1e-3, 0.7, 2.5])
def test_so3_exp_gradcheck(angle):
    w = (random_axes(2) * angle).requires_grad_(True)
    assert torch.autograd.gradcheck(dc.so3_exp, (w,), eps=1e-7, atol=1e-7, rtol=1e-6)
    assert torch.autograd.gradgradcheck(dc.so3_exp, (w,), eps=1e-7, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("angle", [1e-3, 0.01, 0.5, 1.0, 2.0, 2.9, 2.99])
def test_so3_log_inverts_so3_exp(angle):
    w = random_axes(32) * angle
    torch.testing.assert_close(dc.so3_log(dc.so3_exp(w)), w, atol=1e-10 * max(1.0, 1 / (math.pi - angle)), rtol=1e-10)
    # From an independent rotation as well.
    torch.testing.assert_close(dc.so3_log(expm(w)), w, atol=1e-10 * max(1.0, 1 / (math.pi - angle)), rtol=1e-10)


def test_so3_log_random_vectors_below_three():
    w = random_axes(256) * torch.rand(256, 1, dtype=D) * 3.0
    torch.testing.assert_close(dc.so3_log(dc.so3_exp(w)), w, atol=1e-9, rtol=0)
    torch.testing.assert_close(dc.so3_log(torch.eye(3, dtype=D)), torch.zeros(3, dtype=D))


@pytest.mark.parametrize("angle", [1e-7, 1e-5, 1e-4])
def test_so3_log_tiny_angles_coarse(angle):
    # Loose bound that the current implementation meets (see the strict test below).
    w = random_axes(8) * angle
    torch.testing.assert_close(dc.so3_log(dc.so3_exp(w)), w, atol=0, rtol=1e-7)


def test_so3_log_tiny_angles_are_float64_exact():
    w = random_axes(8) * 1e-6
    torch.testing.assert_close(dc.so3_log(dc.so3_exp(w)), w, atol=0, rtol=1e-12)


def test_so3_log_gradient_is_finite_at_identity():
    R = torch.eye(3, dtype=D).requires_grad_(True)
    dc.so3_log(R).sum().backward()
    assert torch.isfinite(R.grad).all()


# ---- look_at ----------------------------------------------------------------------------------

@pytest.mark.parametrize("eye,up", [
    ([0.0, 0.0, 2.5], [0, 1, 0]),
    ([1.2, 0.7, -2.0], [0, 1, 0]),
    ([0.5, 3.0, 0.2], [0, 0, 1]),
    ([-1.0, -1.5, 2.0], [0.3, 1.0, -0.2]),  # up not orthogonal to the view direction
])
def test_look_at_geometry(eye, up):
    H, W = 32, 40
    K = (50.0, 45.0, 19.0, 17.5)  # principal point off-centre on purpose
    target = torch.tensor([0.2, -0.1, 0.3], dtype=D)
    cam = dc.Camera.look_at(eye, target, up, K, (H, W), dtype=D)
    eye_t, up_t = torch.tensor(eye, dtype=D), torch.tensor(up, dtype=D)
    R = cam.R[0]
    torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=D), atol=1e-12, rtol=0)
    assert abs(torch.linalg.det(R).item() - 1) < 1e-12
    torch.testing.assert_close(cam.centers[0], eye_t, atol=1e-12, rtol=0)
    # The target projects to the principal point, in front of the camera, at depth |target - eye|.
    uv, z = cam.project(target[None, None])
    torch.testing.assert_close(uv[0, 0], torch.tensor([19.0, 17.5], dtype=D), atol=1e-10, rtol=0)
    assert abs(z.item() - (target - eye_t).norm().item()) < 1e-12
    # Moving from the target along "up" moves straight up in the image (v falls, u stays).
    uv_up, z_up = cam.project((target + 0.1 * up_t)[None, None])
    assert uv_up[0, 0, 1] < 17.5 - 0.5
    assert abs(uv_up[0, 0, 0].item() - 19.0) < 1e-9
    assert z_up.item() > 0
    # Camera x (image right) is perpendicular to up and the viewing direction.
    zdir = torch.nn.functional.normalize(target - eye_t, dim=0)
    torch.testing.assert_close(R[2], zdir, atol=1e-12, rtol=0)
    assert abs(R[0] @ up_t) < 1e-12


def test_look_at_batches_and_parallel_up_raises():
    eyes = [[0.0, 0.0, 2.0], [2.0, 0.0, 0.0], [0.0, 1.0, 1.0]]
    cams = dc.Camera.look_at(eyes, [0, 0, 0], [0, 1, 0], (30.0, 30.0, 16, 12), (24, 32))
    assert cams.B == 3 and cams.K.shape == (3, 4)
    torch.testing.assert_close(cams.centers, torch.tensor(eyes), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="parallel"):
        dc.Camera.look_at([0.0, 2.0, 0.0], [0, 0, 0], [0, 1, 0], (30.0, 30.0, 16, 12), (24, 32))


def test_intrinsics_accepts_a_3x3_matrix():
    Km = torch.tensor([[50.0, 0, 19.0], [0, 45.0, 17.5], [0, 0, 1]])
    torch.testing.assert_close(dc.Camera.intrinsics(Km), torch.tensor([[50.0, 45.0, 19.0, 17.5]]))
    assert dc.Camera.intrinsics((1.0, 2.0, 3.0, 4.0), B=3).shape == (3, 4)


def test_from_fov_focal_length():
    cam = dc.Camera.from_fov([0.0, 0.0, 2.0], [0, 0, 0], [0, 1, 0], 90.0, (32, 40))
    # 90 degrees horizontal: the image's right edge (u = W) is at 45 degrees.
    torch.testing.assert_close(cam.K[0], torch.tensor([20.0, 20.0, 20.0, 16.0]), atol=1e-5, rtol=0)


# ---- rotation_y_to and the unit-sphere views ------------------------------------------------------

@pytest.mark.parametrize("u", [*np.random.default_rng(0).normal(size=(6, 3)), [0.0, 1.0, 0.0], [0.0, -1.0, 0.0],
                               [1e-14, -1.0, 0.0]])
def test_rotation_y_to_is_a_rotation_taking_y_to_u(u):
    u = np.asarray(u, dtype=float) / np.linalg.norm(u)
    R = dc.rotation_y_to(u)
    assert R.shape == (3, 3)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(R) - 1) < 1e-12
    np.testing.assert_allclose(R @ np.array([0.0, 1.0, 0.0]), u, atol=1e-12)


def test_unit_sphere_views_centres_and_aim():
    cams = dc.Camera.unit_sphere_views(48, azimuths_deg=(0.0, 35.0, 95.0, 215.0), elevation_deg=20.0, distance=2.2)
    assert cams.B == 4 and cams.size == (48, 48)
    torch.testing.assert_close(cams.centers.norm(dim=-1), torch.full((4,), 2.2), atol=1e-5, rtol=0)
    el = math.radians(20.0)
    torch.testing.assert_close(cams.centers[0], torch.tensor([0.0, 2.2 * math.sin(el), 2.2 * math.cos(el)]), atol=1e-5, rtol=0)
    uv, z = cams.project(torch.zeros(4, 1, 3))
    torch.testing.assert_close(uv, torch.full((4, 1, 2), 24.0), atol=1e-4, rtol=0)
    # y up: the world's +y projects above the origin, on the image's centre column.
    uv_up, _ = cams.project(torch.tensor([0.0, 0.5, 0.0]).expand(4, 1, 3))
    assert (uv_up[..., 1] < 24.0).all()
    torch.testing.assert_close(uv_up[..., 0], uv[..., 0], atol=1e-4, rtol=0)


@pytest.mark.parametrize("distance", [1.5, 2.2, 4.0])
def test_unit_sphere_views_fit_the_unit_sphere_in_the_frame(distance):
    size = 40
    cams = dc.Camera.unit_sphere_views(size, azimuths_deg=(35.0, 155.0), elevation_deg=-10.0, distance=distance)
    # The silhouette is the circle of tangent points p (|p| = 1, p . c = 1 for the centre c):
    # it must project inside the frame and reach its edges.
    c = cams.centers.double()  # [B, 3]
    n = c / c.norm(dim=-1, keepdim=True)
    a = torch.linalg.cross(n, torch.tensor([[0.0, 1.0, 0.0]], dtype=D).expand_as(n), dim=-1)
    a = a / a.norm(dim=-1, keepdim=True)
    b = torch.linalg.cross(n, a, dim=-1)
    phi = torch.linspace(0, 2 * math.pi, 721, dtype=D)[None, :, None]
    rho = math.sqrt(1 - 1 / distance**2)
    p = n[:, None] / distance + rho * (torch.cos(phi) * a[:, None] + torch.sin(phi) * b[:, None])
    torch.testing.assert_close(p.norm(dim=-1), torch.ones(2, 721, dtype=D), atol=1e-12, rtol=0)
    uv, z = cams.to(dtype=D).project(p)
    assert (z > 0).all()
    assert uv.min() > -1e-3 and uv.max() < size + 1e-3
    torch.testing.assert_close(uv.amin((1, 2)), torch.zeros(2, dtype=D), atol=1e-3, rtol=0)
    torch.testing.assert_close(uv.amax((1, 2)), torch.full((2,), float(size), dtype=D), atol=1e-3, rtol=0)
    # Rendered: the middle row and column are hit edge to edge, the corners miss.
    out = dc.render(A.Sphere(radius=1.0), cams, dc.TracerConfig.preset("reference", bound_radius=1.05))
    m = size // 2
    assert out.hit[:, m, [0, -1]].all() and out.hit[:, [0, -1], m].all()
    assert not out.hit[:, [0, 0, -1, -1], [0, -1, 0, -1]].any()


# ---- rays, pixel grid, projection ---------------------------------------------------------------

def test_pixel_grid_centres():
    cam = cam64(1, (3, 5))
    g = cam.pixel_grid()
    assert g.shape == (3, 5, 2)
    for i in range(3):
        for j in range(5):
            assert g[i, j].tolist() == [j + 0.5, i + 0.5]


def test_rays_project_back_to_their_pixels():
    cam = cam64(2)
    H, W = cam.size
    uv = torch.rand(2, 100, 2, dtype=D) * torch.tensor([W, H], dtype=D) * 1.4 - 0.2 * torch.tensor([W, H], dtype=D)
    o, d, dz = cam.rays(uv)
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(2, 100, dtype=D), atol=1e-12, rtol=0)
    torch.testing.assert_close(o, cam.centers[:, None].expand(2, 100, 3), atol=0, rtol=0)
    s = torch.rand(2, 100, dtype=D) * 5 + 0.1
    x = o + s[..., None] * d
    uv2, z = cam.project(x)
    torch.testing.assert_close(uv2, uv, atol=1e-10, rtol=0)
    torch.testing.assert_close(z, s * dz, atol=1e-12, rtol=0)
    # Against the hand-written pinhole model too.
    uv3, z3 = pinhole(cam.K, cam.R, cam.t, x)
    torch.testing.assert_close(uv3, uv, atol=1e-10, rtol=0)
    torch.testing.assert_close(z3, z, atol=1e-12, rtol=0)
    # dz is the cosine between the ray and the optical axis.
    torch.testing.assert_close(dz, (d * cam.R[:, 2][:, None]).sum(-1), atol=1e-12, rtol=0)


def test_default_rays_are_the_pixel_centres():
    cam = cam64(2, (4, 6))
    o, d, dz = cam.rays()
    assert d.shape == (2, 24, 3) and dz.shape == (2, 24)
    uv = cam.pixel_grid().reshape(1, -1, 2).expand(2, -1, -1)
    o2, d2, dz2 = cam.rays(uv)
    torch.testing.assert_close(d, d2, atol=0, rtol=0)
    uvp, _ = cam.project(o + d)
    torch.testing.assert_close(uvp, uv, atol=1e-10, rtol=0)
    # The ray through pixel (i, j) = (1, 4): world direction R^T ((u - cx)/fx, (v - cy)/fy, 1).
    fx, fy, cx, cy = cam.K[1].tolist()
    dc_ = torch.tensor([(4.5 - cx) / fx, (1.5 - cy) / fy, 1.0], dtype=D)
    torch.testing.assert_close(d[1, 1 * 6 + 4], cam.R[1].T @ dc_ / dc_.norm(), atol=1e-12, rtol=0)


def test_world_to_camera_and_camera_indexing():
    cam = cam64(3)
    x = torch.randn(3, 7, 3, dtype=D)
    xc = cam.world_to_camera(x)
    torch.testing.assert_close(xc, torch.einsum("bij,bnj->bni", cam.R, x) + cam.t[:, None], atol=1e-12, rtol=0)
    one = cam[1]
    assert one.B == 1
    torch.testing.assert_close(one.project(x[1:2])[0], cam.project(x)[0][1:2], atol=0, rtol=0)


@pytest.mark.parametrize("size", [(64, 80), (16, 20), (45, 17), (33, 41)])
def test_resize_scales_projections_with_the_image(size):
    cam = cam64(2, (32, 40))
    x = torch.randn(2, 50, 3, dtype=D) * 0.5
    uv, z = cam.project(x)
    small = cam.resize(size)
    assert small.size == size
    uv2, z2 = small.project(x)
    scale = torch.tensor([size[1] / 40, size[0] / 32], dtype=D)
    torch.testing.assert_close(uv2, uv * scale, atol=1e-10, rtol=0)
    torch.testing.assert_close(z2, z, atol=0, rtol=0)
    # The image corners still map to the corners (continuous pixel coordinates).
    corners = torch.tensor([[[0.0, 0.0], [40.0, 32.0]]], dtype=D).expand(2, 2, 2)
    o, d, _ = cam.rays(corners)
    uvc, _ = small.project(o + d)
    torch.testing.assert_close(uvc, torch.tensor([[0.0, 0.0], [size[1], size[0]]], dtype=D).expand(2, 2, 2), atol=1e-9, rtol=0)


def test_scaled_halves_the_image():
    cam = cam64(1, (32, 40))
    half = cam.scaled(0.5)
    assert half.size == (16, 20)
    torch.testing.assert_close(half.K, cam.K * 0.5)


# ---- pose updates -----------------------------------------------------------------------------

def test_updated_with_zero_delta_is_the_identity():
    cam = cam64(2)
    same = cam.updated(torch.zeros(2, 6, dtype=D))
    torch.testing.assert_close(same.R, cam.R, atol=1e-15, rtol=0)
    torch.testing.assert_close(same.t, cam.t, atol=1e-15, rtol=0)
    torch.testing.assert_close(same.K, cam.K, atol=0, rtol=0)


def test_updated_left_multiplies_by_the_exponential():
    cam = cam64(2)
    delta = torch.tensor([[0.01, -0.02, 0.015, 0.03, -0.01, 0.05], [-0.2, 0.1, 0.3, 0.0, 0.2, -0.1]], dtype=D)
    new = cam.updated(delta)
    dR = expm(delta[:, :3])
    torch.testing.assert_close(new.R, dR @ cam.R, atol=1e-12, rtol=0)
    torch.testing.assert_close(new.t, (dR @ cam.t[..., None])[..., 0] + delta[:, 3:], atol=1e-12, rtol=0)
    # As a transform of camera-frame points: x_c' = dR x_c + v.
    x = torch.randn(2, 9, 3, dtype=D)
    xc = cam.world_to_camera(x)
    torch.testing.assert_close(new.world_to_camera(x), torch.einsum("bij,bnj->bni", dR, xc) + delta[:, None, 3:], atol=1e-12, rtol=0)
    # R stays a rotation.
    torch.testing.assert_close(new.R @ new.R.transpose(1, 2), torch.eye(3, dtype=D).expand(2, 3, 3), atol=1e-12, rtol=0)


def test_updated_gradient_at_zero_matches_finite_differences():
    cam = cam64(2)
    x = torch.randn(2, 30, 3, dtype=D) * 0.4
    target = torch.rand(2, 30, 2, dtype=D) * torch.tensor([40.0, 32.0], dtype=D)

    def loss(delta):
        uv, z = cam.updated(delta).project(x)
        return ((uv - target) ** 2).sum() + z.sum()

    delta = torch.zeros(2, 6, dtype=D, requires_grad=True)
    loss(delta).backward()
    g = delta.grad
    assert torch.isfinite(g).all() and (g.abs() > 0).all()
    h = 1e-6
    fd = torch.zeros_like(g)
    for b in range(2):
        for k in range(6):
            e = torch.zeros(2, 6, dtype=D)
            e[b, k] = h
            fd[b, k] = (loss(e) - loss(-e)) / (2 * h)
    torch.testing.assert_close(g, fd, rtol=1e-6, atol=1e-6)
    # float32 at exactly zero: finite too (the so3_exp Taylor branch).
    d32 = torch.zeros(2, 6, requires_grad=True)
    uv, _ = cam.to(dtype=torch.float32).updated(d32).project(x.float())
    ((uv - target.float()) ** 2).sum().backward()
    assert torch.isfinite(d32.grad).all()


# ---- validate ---------------------------------------------------------------------------------

def _two_views():
    return dc.Camera.look_at([[0.0, 0.0, 2.5], [2.5, 0.0, 0.0]], [0, 0, 0], [0, 1, 0], (30.0, 30.0, 16, 12), (24, 32))


def test_validate_accepts_good_cameras():
    _two_views().validate()


@pytest.mark.parametrize("k", [0, 1])
def test_validate_zero_focal_names_the_view(k):
    cams = _two_views()
    K = cams.K.clone()
    K[1, k] = 0.0
    with pytest.raises(ValueError, match="view 1"):
        dc.Camera(K, cams.R, cams.t, cams.size).validate()


def test_validate_nan_intrinsics_names_the_view():
    cams = _two_views()
    K = cams.K.clone()
    K[1, 2] = float("nan")
    with pytest.raises(ValueError, match="view 1"):
        dc.Camera(K, cams.R, cams.t, cams.size).validate()
    K = cams.K.clone()
    K[0, 3] = float("inf")
    with pytest.raises(ValueError, match="view 0"):
        dc.Camera(K, cams.R, cams.t, cams.size).validate()


@pytest.mark.parametrize("which", ["R", "t"])
def test_validate_nan_pose_raises(which):
    cams = _two_views()
    R, t = cams.R.clone(), cams.t.clone()
    (R if which == "R" else t)[1].view(-1)[0] = float("nan")
    with pytest.raises(ValueError):
        dc.Camera(cams.K, R, t, cams.size).validate()


@pytest.mark.parametrize("which", ["R", "t"])
def test_validate_nan_pose_names_the_view(which):
    cams = _two_views()
    R, t = cams.R.clone(), cams.t.clone()
    (R if which == "R" else t)[1].view(-1)[0] = float("nan")
    with pytest.raises(ValueError, match="view 1"):
        dc.Camera(cams.K, R, t, cams.size).validate()


def test_validate_non_positive_size():
    cams = _two_views()
    with pytest.raises(ValueError, match="size"):
        dc.Camera(cams.K, cams.R, cams.t, (0, 32)).validate()


# ---- Sim3 -------------------------------------------------------------------------------------

def test_sim3_identity():
    S = dc.Sim3.identity()
    x = torch.randn(10, 3)
    torch.testing.assert_close(S.apply(x), x, atol=0, rtol=0)
    assert len(S.parameters()) == 3


def test_sim3_apply_inverse_roundtrip():
    S = dc.Sim3(torch.tensor([0.4], dtype=D), torch.tensor([0.3, -1.1, 0.7], dtype=D), torch.tensor([0.5, -2.0, 1.0], dtype=D))
    x = torch.randn(4, 25, 3, dtype=D)
    torch.testing.assert_close(S.inverse_apply(S.apply(x)), x, atol=1e-12, rtol=0)
    torch.testing.assert_close(S.apply(S.inverse_apply(x)), x, atol=1e-12, rtol=0)
    # x_w = s R x_c + t with R = exp(rot^), s = exp(log_scale).
    R = expm(S.rot)
    torch.testing.assert_close(S.apply(x), math.exp(0.4) * x @ R.T + S.trans, atol=1e-12, rtol=0)
    # Distances scale by s.
    y = S.apply(x)
    torch.testing.assert_close((y[:, 1:] - y[:, :1]).norm(dim=-1), math.exp(0.4) * (x[:, 1:] - x[:, :1]).norm(dim=-1), atol=1e-12, rtol=0)


@pytest.mark.parametrize("angle", [0.0, 0.2, 1.3, 2.8])
def test_sim3_from_matrix_reproduces_the_similarity(angle):
    R = expm(random_axes(1)[0] * angle)
    t = torch.tensor([0.3, -0.7, 1.9], dtype=D)
    s = 2.5
    S = dc.Sim3.from_matrix(s, R, t)
    x = torch.randn(40, 3, dtype=D)
    want = s * x @ R.T + t
    torch.testing.assert_close(S.apply(x.float()).double(), want, atol=2e-5, rtol=1e-5)
    torch.testing.assert_close(S.scale.double(), torch.tensor([s], dtype=D), atol=1e-6, rtol=0)
    torch.testing.assert_close(S.R.double(), R, atol=2e-6, rtol=0)


def test_sim3_gradients_reach_every_parameter():
    log_scale = torch.tensor([0.2], dtype=D, requires_grad=True)
    rot = torch.tensor([0.1, 0.4, -0.3], dtype=D, requires_grad=True)
    trans = torch.tensor([0.0, 1.0, -1.0], dtype=D, requires_grad=True)
    S = dc.Sim3(log_scale, rot, trans)
    x = torch.randn(20, 3, dtype=D)
    w = torch.randn(20, 3, dtype=D)
    (S.apply(x) * w).sum().backward()
    # Closed forms: d/dtrans = sum of weights; d/dlog_scale = <w, s R x>.
    torch.testing.assert_close(trans.grad, w.sum(0), atol=1e-12, rtol=0)
    sRx = math.exp(0.2) * x @ expm(rot.detach()).T
    torch.testing.assert_close(log_scale.grad, (w * sRx).sum().reshape(1), atol=1e-12, rtol=0)
    assert torch.isfinite(rot.grad).all() and rot.grad.abs().sum() > 0

    def f(r):
        return (dc.Sim3(log_scale.detach(), r, trans.detach()).apply(x) * w).sum()

    assert torch.autograd.gradcheck(f, (rot.detach().clone().requires_grad_(True),))
    # At exactly zero rotation the gradient is finite as well.
    rot0 = torch.zeros(3, dtype=D, requires_grad=True)
    f(rot0).backward()
    assert torch.isfinite(rot0.grad).all()
    torch.testing.assert_close(rot0.grad, torch.linalg.cross(math.exp(0.2) * x, w).sum(0), atol=1e-12, rtol=0)


# ---- camera gradients through the renderer --------------------------------------------------------

def _interior(hit, z_true, margin=3):
    m = hit & torch.isfinite(z_true)
    return m & ~torch.nn.functional.max_pool2d((~m).float()[:, None], 2 * margin + 1, 1, margin)[:, 0].bool()


@pytest.mark.parametrize("view", [0, 1])
@pytest.mark.parametrize("weights", ["sum", "signed"])
def test_render_depth_gradient_wrt_camera_translation_matches_finite_differences(view, weights):
    sphere = A.Sphere(0.5)
    cfg = dc.TracerConfig.preset("dist", gradient="implicit")
    cams = front_camera((32, 40), B=2)[view]
    t = cams.t.clone().requires_grad_(True)
    out = dc.render(sphere, dc.Camera(cams.K, cams.R, t, cams.size), cfg)
    _, z = truth(sphere, cams)
    m = _interior(out.hit, z)
    assert m.sum() > 60
    # "sum": the plain sum of interior depths (dominated by t_z); "signed": random signed
    # weights, so the lateral components are far from zero too.
    w = torch.ones(int(m.sum())) if weights == "sum" else torch.rand(int(m.sum())) * 2 - 1
    (out.depth[m] * w).sum().backward()
    g = t.grad[0].double()
    assert torch.isfinite(g).all()

    def objective(dt):
        c = dc.Camera(cams.K, cams.R, cams.t + dt, cams.size)
        with torch.no_grad():
            o = dc.render(sphere, c, dc.TracerConfig.preset("reference"))
        assert o.hit[m].all()
        return (o.depth[m].double() * w.double()).sum().item()

    fd = _central_differences(objective, 3)
    assert (g - fd).norm() / fd.norm() < 2e-2, (g, fd)
    if weights == "sum":
        # x_c = R x + t: raising t_z pushes every point 1 further away, and the ray then meets the
        # sphere where it curves away, so d(sum depth)/d t_z >= #pixels.
        assert fd[2] > m.sum() and g[2] > m.sum()
    else:
        assert fd[:2].abs().min() > 0.05 * fd.norm()


def test_render_depth_gradient_wrt_pose_delta_matches_finite_differences():
    sphere = A.Sphere(0.5)
    cfg = dc.TracerConfig.preset("dist", gradient="implicit")
    cams = front_camera((32, 40), B=2)[1]
    delta = torch.zeros(1, 6, requires_grad=True)
    out = dc.render(sphere, cams.updated(delta), cfg)
    _, z = truth(sphere, cams)
    m = _interior(out.hit, z)
    w = torch.rand(int(m.sum()))
    (out.depth[m] * w).sum().backward()
    g = delta.grad[0].double()
    assert torch.isfinite(g).all()

    def objective(e):
        with torch.no_grad():
            o = dc.render(sphere, cams.updated(e[None]), dc.TracerConfig.preset("reference"))
        assert o.hit[m].all()
        return (o.depth[m].double() * w.double()).sum().item()

    fd = _central_differences(objective, 6)
    assert (g - fd).norm() / fd.norm() < 2e-2, (g, fd)


def _central_differences(objective, n: int, h: float = 1e-3) -> torch.Tensor:
    """d objective / d e_k at 0 for k < n, by central differences (float64)."""
    fd = torch.zeros(n, dtype=D)
    for k in range(n):
        e = torch.zeros(n)
        e[k] = h
        fd[k] = (objective(e) - objective(-e)) / (2 * h)
    return fd


@pytest.mark.parametrize("angle", [math.pi - 1e-2, math.pi - 1e-6, math.pi])
def test_so3_log_near_pi(angle):
    # The alignment stage tries headings of exactly 180 degrees.
    for axis in (torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), torch.nn.functional.normalize(torch.tensor([0.3, -0.8, 0.5], dtype=torch.float64), dim=0)):
        R = dc.so3_exp(axis * angle)
        w = dc.so3_log(R)
        assert torch.isfinite(w).all()
        torch.testing.assert_close(dc.so3_exp(w), R, atol=1e-6, rtol=0)
