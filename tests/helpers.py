"""Shared test utilities: closed-form truth, counting fields, finiteness checks."""
from __future__ import annotations

import math

import torch

import dist_core as dc
from dist_core import losses


class Counting(dc.Field):
    """Wraps a field and counts the points it is asked about: an independent query count."""

    def __init__(self, field):
        super().__init__()
        self.inner = field
        self.n = 0

    def forward(self, x):
        self.n += x.shape[0]
        return self.inner(x)


def front_camera(size=(96, 128), dist=2.5, f=None, B=1, dtype=torch.float32):
    H, W = size
    f = f or 1.2 * W
    eyes = [[0.0, 0.0, dist], [dist * 0.8, 0.6, dist * 0.6], [-dist * 0.7, -0.3, -dist * 0.7]][:B]
    return dc.Camera.look_at(eyes, [0, 0, 0], [0, 1, 0], (f, f, W / 2, H / 2), size, dtype=dtype)


def truth(field, cams):
    """Closed-form distance along each ray [B, H, W] (inf on a miss) and z-depth."""
    o, d, dz = cams.rays()
    # Closed forms assume unit directions: renormalise the renderer's rays in float64.
    d64 = d.reshape(-1, 3).double()
    t = field.intersect(o.reshape(-1, 3).double(), d64 / d64.norm(dim=-1, keepdim=True)).to(o.dtype)
    t = t.reshape(cams.B, *cams.size)
    return t, t * dz.reshape(t.shape)


def boundary_band(mask: torch.Tensor) -> torch.Tensor:
    """Pixels whose 3x3 neighbourhood is not uniform in ``mask`` [B, H, W]."""
    m = mask.float()[:, None]
    mx = torch.nn.functional.max_pool2d(m, 3, 1, 1)
    mn = -torch.nn.functional.max_pool2d(-m, 3, 1, 1)
    return (mx != mn)[:, 0]


def check_finite(field, cams, cfg, params=(), mask=None, depth_obs=None):
    """Render with grad; every output, every loss and every gradient must be finite."""
    for p in params:
        p.grad = None
    out = dc.render(field, cams, cfg)
    for name in ("depth", "normal", "min_abs_sdf", "min_sdf", "points"):
        v = getattr(out, name)
        assert torch.isfinite(v).all(), f"{name} has non-finite values"
    mask = out.hit.clone() if mask is None else mask
    depth_obs = out.depth.detach() + 0.01 if depth_obs is None else depth_obs
    img = torch.rand(cams.B, *cams.size, 3)
    terms = {
        "depth": losses.depth_loss(out, depth_obs),
        "silhouette": losses.silhouette_loss(out, ~mask),
        "normal": losses.normal_loss(out, torch.nn.functional.normalize(torch.ones(*out.normal.shape), dim=-1)),
        "warp": losses.warp_loss(out, cams, img, img, out.depth.detach()),
    }
    total = sum(terms.values())
    for k, v in terms.items():
        assert torch.isfinite(v), f"{k} loss is not finite"
    if params and total.requires_grad:
        total.backward()
        for p in params:
            assert p.grad is None or torch.isfinite(p.grad).all(), "non-finite gradient"
    return out


def ray_through(cam_z: float, offset: float, f: float, W: int, H: int):
    """Pixel u of a camera at (0, 0, cam_z) looking at the origin whose ray passes at ``offset``
    from the origin (closed form: sin(theta) = offset / cam_z)."""
    th = math.asin(offset / cam_z)
    return W / 2 + f * math.tan(th)
