"""The field protocol every renderer input follows.

A field is a torch module mapping points ``(P, 3)`` (in the field's own frame) to signed
distances ``(P,)``: negative inside, positive outside, zero on the surface. It is
differentiable in its parameters and in the points. The renderer counts every point it
passes to a field, so a field must not be called behind the renderer's back.
"""
from __future__ import annotations

import torch


class Field(torch.nn.Module):
    """Base class: subclasses implement ``forward(points) -> sdf``.

    Optional hooks:
    - ``intersect(origins, dirs) -> t``: closed-form first hit along unit rays (tests' truth).
    - ``for_marching(dtype) -> Field``: a graph-free copy tuned for the no-grad march
      (e.g. a decoder with its code folded into biases, cast to bf16). Default: ``self``.
    """

    def forward(self, points: torch.Tensor) -> torch.Tensor:  # points [P, 3] -> [P]
        raise NotImplementedError

    def intersect(self, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        """First ``t >= 0`` with ``f(o + t d) = 0``; ``inf`` where the ray misses.

        origins, dirs: [N, 3], dirs unit length. Returns [N].
        """
        raise NotImplementedError(f"{type(self).__name__} has no closed-form intersection")

    def for_marching(self, dtype: torch.dtype) -> "Field":
        return self


def marching(field, dtype: torch.dtype):
    """``field.for_marching(dtype)`` where the field has the hook (a plain torch module that
    is not a :class:`Field` may not), else the field itself."""
    return field.for_marching(dtype) if hasattr(field, "for_marching") else field


class QueryCounter:
    """Counts every point handed to the field: ``stats.queries`` is exact by construction.

    Calls ``field`` on points [P, 3] (in chunks of at most ``chunk`` points) and returns
    [P] in the points' dtype; ``n`` is the running total of points evaluated.
    """

    def __init__(self, field, chunk: int):
        self.field, self.chunk, self.n = field, chunk, 0

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        self.n += x.shape[0]
        if x.shape[0] <= self.chunk:
            return self.field(x).to(x.dtype)
        return torch.cat([self.field(c).to(x.dtype) for c in x.split(self.chunk)])
