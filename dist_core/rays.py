"""Ray helpers shared by the tracer, the renderer and the analytic fields' closed forms."""
from __future__ import annotations

from typing import Optional, Sequence, Tuple, Union

import torch


def ray_sphere(
    origins: torch.Tensor,
    dirs: torch.Tensor,
    radius: Union[float, torch.Tensor],
    center: Optional[Union[Sequence[float], torch.Tensor]] = None,
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Intersect unit rays ``[N, 3]`` with a sphere: ``(t_near, t_far, hit)``, each ``[N]``.

    ``t_near`` is negative when the origin is inside (callers clamp to 0). ``hit`` is False
    when the line misses or the sphere lies entirely behind the origin; both t are then
    ``inf``. A tangent ray counts as a hit with ``t_near == t_far``.
    """
    r = torch.as_tensor(radius).to(origins)
    oc = origins if center is None else origins - torch.as_tensor(center).to(origins)
    b = (oc * dirs).sum(-1)
    disc = b * b - ((oc * oc).sum(-1) - r * r)
    line_hit = disc >= 0
    # sqrt only of positive values: sqrt'(0) = inf turns even a zero upstream gradient into
    # NaN, so misses and exact tangents would poison the gradients of every other ray.
    pos = disc > 0
    sq = torch.where(pos, torch.sqrt(torch.where(pos, disc, torch.ones_like(disc))), torch.zeros_like(disc))
    t_near = -b - sq
    t_far = -b + sq
    hit = line_hit & (t_far >= 0)
    inf = torch.full_like(b, float("inf"))
    return torch.where(hit, t_near, inf), torch.where(hit, t_far, inf), hit
