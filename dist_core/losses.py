"""Losses on rendered outputs (DIST section 4 and its multi-view experiments).

Every loss returns a scalar that stays finite when nothing is hit or nothing is observed
(empty selections give 0 with a graph attached, so ``backward`` still works).
"""
from __future__ import annotations

import torch

from .camera import Camera
from .renderer import RenderOutput


def _mean(x: torch.Tensor, m: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Mean of x over the boolean selection m; a zero tied to ``like``'s graph if m is empty."""
    n = m.sum()
    if n == 0:
        return (like * 0).sum()
    return torch.where(m, x, torch.zeros_like(x)).sum() / n


def valid_depth(depth: torch.Tensor) -> torch.Tensor:
    """Where observed depth is valid: finite and positive (0 or NaN marks a missing value)."""
    return torch.isfinite(depth) & (depth > 0)


def depth_loss(out: RenderOutput, depth: torch.Tensor, kind: str = "l1") -> torch.Tensor:
    """Rendered vs observed z-depth over pixels both hit and observed.

    depth: [B, H, W] (dense or sparse: 0/NaN = missing), or [B, N] matching ``uv`` renders.
    """
    m = valid_depth(depth) & out.hit
    obs = torch.where(m, depth, torch.zeros_like(depth))
    r = out.depth - obs
    r = r.abs() if kind == "l1" else r * r
    return _mean(r, m, out.depth)


def silhouette_loss(out: RenderOutput, mask: torch.Tensor, margin: float = 1e-2,
                    miss_weight: float = 1.0, weight: torch.Tensor | None = None) -> torch.Tensor:
    """DIST's silhouette loss on the smallest f along each ray.

    Object pixels the render misses pull that value down to 0 (``relu(f_min)``); background
    pixels it hits push their value up (``relu(margin - f_min)``): the surface value, f ~ 0,
    or, when rendered with ``background=~mask``, the deepest f along the ray, so that the
    loss measures how far the ray is from missing. The margin, above any convergence
    threshold, keeps the gradient alive. ``miss_weight`` scales the missed object pixels'
    term: every wrong pixel pulls with a unit gradient on its f, and left equal the two kinds
    settle on thin parts too thin and narrow gaps filled (see the optimize stage).
    mask: [B, H, W] (or [B, N]) bool; ``weight``: the same shape, each pixel's weight (0 or
    False where the mask's label is not to be trusted; sampled rays: 1 / their chance of being
    drawn), or None. Averaged over all pixels.
    """
    mask = mask.bool()
    f = out.min_sdf
    loss = miss_weight * torch.where(mask & ~out.hit, torch.relu(f), torch.zeros_like(f))
    loss = loss + torch.where(~mask & out.hit, torch.relu(margin - f), torch.zeros_like(f))
    if weight is not None:
        loss = loss * weight.to(loss.dtype)
    return loss.mean()


def normal_loss(out: RenderOutput, normal: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """1 - cosine between rendered and observed world-frame normals [B, H, W, 3]."""
    m = out.hit & (normal.norm(dim=-1) > 0.5)
    if valid is not None:
        m = m & valid.bool()
    cos = (out.normal * normal).sum(-1)
    return _mean(1 - cos, m, out.normal)


def sample_image(img: torch.Tensor, uv: torch.Tensor, mode: str = "bilinear") -> torch.Tensor:
    """Sample img [B, H, W, C] at pixel coordinates uv [B, N, 2] -> [B, N, C] (zeros outside)."""
    B, H, W, C = img.shape
    grid = torch.stack([uv[..., 0] / W * 2 - 1, uv[..., 1] / H * 2 - 1], -1)[:, None]  # [B, 1, N, 2]
    s = torch.nn.functional.grid_sample(img.permute(0, 3, 1, 2), grid.to(img.dtype), mode=mode, align_corners=False)
    return s[:, :, 0].permute(0, 2, 1)


def warp_loss(out1: RenderOutput, cam2: Camera, img1: torch.Tensor, img2: torch.Tensor,
              depth2: torch.Tensor, agree: float = 0.015) -> torch.Tensor:
    """Two-view photometric consistency (DIST's multi-view loss).

    out1: render of view 1 (with grad), whole image or ``uv`` pixels; cam2: view 2 (B views
    paired with out1's); img1: view 1's colours at out1's pixels, [B, H1, W1, C] or [B, N, C];
    img2: [B, H, W, C] colours of view 2 at cam2's image size; depth2: [B, Hd, Wd] view 2's
    depth rendered without grad (0 = no surface), at cam2's size or a coarser one (sampled at
    the same place in the image). View-1 hits are projected into view 2; a point counts only
    where its depth agrees with view 2's render to ``agree`` of that depth (the occlusion
    test; relative, so it holds in a world of any scale, COLMAP's arbitrary one included) and
    it lands inside the image. L1 between view 1's colour and view 2's bilinear sample.
    """
    B, H, W, C = img2.shape  # the image the points land in
    pts = out1.points.reshape(B, -1, 3)
    uv2, z2 = cam2.project(pts)
    Hd, Wd = depth2.shape[-2:]
    scale = torch.tensor([Wd / W, Hd / H], dtype=uv2.dtype, device=uv2.device)
    d2 = sample_image(depth2[..., None], uv2.detach() * scale, mode="nearest")[..., 0]
    inside = (uv2[..., 0] >= 0) & (uv2[..., 0] <= W) & (uv2[..., 1] >= 0) & (uv2[..., 1] <= H) & (z2 > 0)
    vis = out1.hit.reshape(B, -1) & inside & (d2 > 0) & ((z2.detach() - d2).abs() < agree * d2)
    c2 = sample_image(img2, uv2)
    c1 = img1.reshape(B, -1, C)
    return _mean((c1 - c2).abs().mean(-1), vis, pts)


def code_regularizer(code: torch.Tensor, sigma: float = 1.0) -> torch.Tensor:
    """DeepSDF's prior on the shape code: mean(z^2) / sigma^2."""
    return (code * code).mean() / (sigma * sigma)
