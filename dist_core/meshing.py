"""Surface extraction from signed distance fields, surface sampling and mesh export.

A field is any callable ``points [P, 3] float tensor -> sdf [P]`` (or ``[P, 1]``),
negative inside, positive outside (the :class:`dist_core.field.Field` protocol).

``marching_cubes`` samples the field on the regular grid ``lo + i * voxel``,
``i = 0 .. resolution - 1``, ``voxel = (hi - lo) / (resolution - 1)`` on every axis, and
maps skimage's index-space vertices back with exactly the same formula (DeepSDF's
reference code divided indices by ``resolution`` instead, shifting meshes by up to one
voxel).

Empty-space skipping (``skip_empty=True``) walks an octree of index blocks from coarse to
fine. A block is skipped when the field value at its centre ``c`` satisfies

    |f(c) - level| > L * (half_diag + sqrt(3) * voxel)  (+ a tiny float margin)

where ``half_diag`` is the largest distance from ``c`` to a grid point of the block and
``L`` the Lipschitz bound (1 for a true distance field). Then every grid point of the
block, *and every corner of any cell containing one of them* (cell diagonal
``sqrt(3) * voxel``), has the sign of ``f(c) - level``: no marching-cubes cell that contains
a skipped point has a sign change, so such cells emit nothing, and the cells that do emit
triangles see only genuinely evaluated values (Lewiner's ambiguity tests use only a cell's
own corners). Skipped points are filled with the sign-correct bound
``f(c) - sign(f(c) - level) * L * half_diag``. For a field that satisfies the bound, and
evaluates each point independently of its batch, the mesh is therefore identical, array
for array, to the dense one. DeepSDF decoders are only approximately 1-Lipschitz (at best
within the training clamp, and a matmul may round differently per batch size): pass a
larger ``lipschitz`` to be conservative, or ``skip_empty=False`` for the reference.
"""
from __future__ import annotations

import math
import warnings
from os import PathLike
from typing import Callable, Sequence

import numpy as np
import torch

__all__ = [
    "marching_cubes",
    "grid_points",
    "sample_surface",
    "export_mesh",
]

FieldFn = Callable[[torch.Tensor], torch.Tensor]


def _new_stats(resolution: int) -> dict:
    """Stats dict returned with ``return_stats=True``.

    queries: points passed to the field (octree block centres included).
    dense_queries: ``resolution ** 3``, the dense grid's cost.
    evaluated: grid points actually evaluated (``queries`` minus block centres).
    blocks_skipped: octree blocks (of any size) proven free of the surface.
    """
    return {"queries": 0, "dense_queries": int(resolution) ** 3, "evaluated": 0, "blocks_skipped": 0}


def _bounds(bounds) -> tuple[float, float]:
    lo, hi = (float(b) for b in bounds)
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        raise ValueError(f"bounds must be finite with lo < hi, got {bounds!r}")
    return lo, hi


def _resolve_device(field: FieldFn, device) -> torch.device:
    if device is not None:
        return torch.device(device)
    if isinstance(field, torch.nn.Module):
        for t in field.parameters():
            return t.device
        for t in field.buffers():
            return t.device
    return torch.device("cpu")


class _Evaluator:
    """Evaluates the field at flat grid indices, in chunks, counting queries."""

    def __init__(self, field, resolution, lo, voxel, chunk, device, dtype):
        self.field = field
        self.R = resolution
        self.lo = lo
        self.voxel = voxel
        self.chunk = int(chunk)
        self.device = device
        self.dtype = dtype
        self.queries = 0
        if self.chunk < 1:
            raise ValueError("chunk must be >= 1")

    def world(self, idx: torch.Tensor) -> torch.Tensor:
        """[N, 3] (possibly fractional) index coordinates -> world points, float64."""
        return idx.to(torch.float64) * self.voxel + self.lo

    def __call__(self, idx3: torch.Tensor) -> np.ndarray:
        """idx3 [N, 3] index coordinates (float64 or int) -> sdf values, float64 numpy."""
        idx3 = idx3.contiguous()
        n = int(idx3.shape[0])
        out = np.empty(n, dtype=np.float64)
        for s in range(0, n, self.chunk):
            # Always a fresh C-contiguous [n, 3] batch: some kernels (e.g. torch.norm over
            # dim 1) round differently for other memory layouts, and dense and sparse grids
            # must see bitwise-identical values at the same points.
            pts = (
                self.world(idx3[s : s + self.chunk])
                .to(device=self.device, dtype=self.dtype)
                .contiguous()
            )
            val = self.field(pts)
            val = val.reshape(-1)
            if val.shape[0] != pts.shape[0]:
                raise ValueError(
                    f"field returned {tuple(val.shape)} values for {pts.shape[0]} points"
                )
            out[s : s + pts.shape[0]] = val.detach().to("cpu", torch.float64).numpy()
        self.queries += n
        return out


def _unravel(flat: torch.Tensor, R: int) -> torch.Tensor:
    i = torch.div(flat, R * R, rounding_mode="floor")
    rem = flat - i * (R * R)
    j = torch.div(rem, R, rounding_mode="floor")
    k = rem - j * R
    return torch.stack((i, j, k), dim=1)


def _dense_volume(ev: _Evaluator) -> np.ndarray:
    R = ev.R
    vol = np.empty(R**3, dtype=np.float32)
    step = max(ev.chunk, 1)
    for s in range(0, R**3, step):
        flat = torch.arange(s, min(s + step, R**3), dtype=torch.int64)
        vol[s : s + flat.shape[0]] = ev(_unravel(flat, R))
    return vol.reshape(R, R, R)


def _block_geometry(b: np.ndarray, size: int, R: int):
    """Blocks with integer coords b [N, 3] of edge ``size`` (grid points), clipped to R.

    Returns centre index coordinates [N, 3] and half diagonals [N] (index units).
    """
    start = b * size
    n = np.minimum(size, R - start)  # points per axis, >= 1
    centre = start + (n - 1) / 2.0
    half_diag = np.sqrt((((n - 1) / 2.0) ** 2).sum(axis=1))
    return centre, half_diag


def _upsample(a: np.ndarray, factor: int, n: int) -> np.ndarray:
    """Repeat every cell ``factor`` times per axis, cropped to ``n`` per axis."""
    if factor > 1:
        a = np.repeat(np.repeat(np.repeat(a, factor, 0), factor, 1), factor, 2)
    return a[:n, :n, :n]


def _sparse_volume(ev: _Evaluator, level: float, leaf: int, lipschitz: float, stats):
    """Octree empty-space skipping; returns the [R, R, R] float32 volume."""
    R = ev.R
    leaf = max(1, int(leaf))
    # Top blocks: the coarsest power-of-two multiple of `leaf` giving >= 4 blocks per axis.
    top = leaf
    while -(-R // (top * 2)) >= 4:
        top *= 2
    nb = -(-R // top)
    active = np.ones((nb,) * 3, dtype=bool)  # blocks not yet proven surface-free
    fill = np.full((nb,) * 3, np.nan, dtype=np.float32)  # values for skipped blocks
    size = top
    margin_extra = math.sqrt(3.0)  # any MC cell containing a skipped point stays sign-constant
    slack = 1e-5 * max(1.0, abs(ev.lo), abs(ev.lo + (R - 1) * ev.voxel))  # float rounding
    while size > leaf:
        b = np.argwhere(active)
        if b.shape[0] == 0:
            break
        centre, half_diag = _block_geometry(b, size, R)
        vals = ev(torch.from_numpy(centre)) - level
        bound = lipschitz * (half_diag + margin_extra) * ev.voxel * (1.0 + 1e-3) + slack
        skip = np.abs(vals) > bound
        stats["blocks_skipped"] += int(skip.sum())
        if skip.any():
            bs = b[skip]
            # Sign-correct lower bound on |f - level| over the block.
            v = vals[skip]
            fill[bs[:, 0], bs[:, 1], bs[:, 2]] = (
                v - np.sign(v) * lipschitz * half_diag[skip] * ev.voxel + level
            )
            active[bs[:, 0], bs[:, 1], bs[:, 2]] = False
        # Refine: every block becomes 8 children of half the size.
        nb = -(-R // (size // 2))
        active = _upsample(active, 2, nb)
        fill = _upsample(fill, 2, nb)
        size //= 2

    vol = np.ascontiguousarray(_upsample(fill, size, R))
    # Every grid point of a block still active is evaluated (lexicographic order).
    idx = np.argwhere(_upsample(active, size, R))
    if idx.shape[0]:
        vol[idx[:, 0], idx[:, 1], idx[:, 2]] = ev(torch.from_numpy(idx))
    stats["evaluated"] = int(idx.shape[0])
    return vol  # NaN only where the field itself returned NaN (rejected by the caller)


def marching_cubes(
    field: FieldFn,
    resolution: int = 256,
    bounds: Sequence[float] = (-1.0, 1.0),
    level: float = 0.0,
    chunk: int = 65536,
    skip_empty: bool = True,
    device=None,
    dtype: torch.dtype = torch.float32,
    *,
    return_stats: bool = False,
    block: int = 1,
    lipschitz: float = 1.0,
):
    """Extract the ``level`` iso-surface of ``field`` over the cube ``[lo, hi]^3``.

    Args:
        field: callable ``[P, 3] -> [P]`` (or ``[P, 1]``); evaluated under ``torch.no_grad``.
        resolution: grid samples per axis (>= 2); voxel = ``(hi - lo) / (resolution - 1)``.
        bounds: ``(lo, hi)``, the same on every axis.
        level: iso value.
        chunk: max points per field call.
        skip_empty: octree empty-space skipping (see module docstring); the mesh is identical
            to the dense one for any field with Lipschitz constant <= ``lipschitz``.
        device, dtype: where / in which precision query points are made (``device=None``:
            the field's parameter device, else CPU).
        return_stats: also return a stats dict: ``{"queries", "dense_queries", "evaluated",
            "blocks_skipped"}`` (``queries`` = points passed to the field).
        block: leaf block edge (grid points, power-of-two steps above it) of the octree: the
            finest blocks whose centres are tested have edge ``2 * block``; every point of
            a surviving leaf block is evaluated. 1 (default) needs the fewest queries.
        lipschitz: Lipschitz bound assumed by the skipping test.

    Returns:
        ``(verts [V, 3] float64 world coords, faces [F, 3] int64)``, faces wound so normals
        point toward increasing sdf (outward); plus ``stats`` when ``return_stats``. A field
        without a level crossing in the grid gives ``V = F = 0`` arrays. Raises
        ``ValueError`` if the field returns NaN / inf on the grid.
    """
    from skimage import measure

    R = int(resolution)
    if R < 2:
        raise ValueError("resolution must be >= 2")
    if not lipschitz > 0:
        raise ValueError("lipschitz must be > 0")
    lo, hi = _bounds(bounds)
    voxel = (hi - lo) / (R - 1)
    level = float(level)
    dev = _resolve_device(field, device)
    ev = _Evaluator(field, R, lo, voxel, chunk, dev, dtype)
    stats = _new_stats(R)

    with torch.no_grad():
        if skip_empty:
            vol = _sparse_volume(ev, level, block, float(lipschitz), stats)
        else:
            vol = _dense_volume(ev)
            stats["evaluated"] = R**3
    stats["queries"] = ev.queries

    verts = np.zeros((0, 3), dtype=np.float64)
    faces = np.zeros((0, 3), dtype=np.int64)
    finite = np.isfinite(vol)
    if finite.any():
        vmin, vmax = float(vol[finite].min()), float(vol[finite].max())
    else:
        vmin = vmax = float("nan")
    # skimage needs a strict crossing; "all >= level" / "all <= level" means no surface.
    if finite.all() and vmin < level < vmax:
        try:
            with warnings.catch_warnings():
                # skimage 0.26 sets ndarray.shape, deprecated in numpy 2.5: not ours to fix.
                warnings.filterwarnings(
                    "ignore", message="Setting the shape on a NumPy array",
                    category=DeprecationWarning,
                )
                # skimage's "descent" winding is the one whose normals point toward
                # increasing values, i.e. outward for an SDF (checked: volume > 0).
                v_idx, f, _, _ = measure.marching_cubes(
                    vol, level=level, gradient_direction="descent", method="lewiner"
                )
        except RuntimeError:  # "No surface found at the given iso value."
            v_idx, f = None, None
        if v_idx is not None and len(f):
            # Exact inverse of the sampling map: world = index * voxel + lo.
            verts = v_idx.astype(np.float64) * voxel + lo
            faces = np.ascontiguousarray(f, dtype=np.int64)
    elif not finite.all():
        raise ValueError("field returned non-finite values on the marching-cubes grid")

    if return_stats:
        return verts, faces, stats
    return verts, faces


def grid_points(resolution: int, bounds: Sequence[float] = (-1.0, 1.0)) -> np.ndarray:
    """The world coordinates ``marching_cubes`` samples, ``[R, R, R, 3]`` float64
    (``[i, j, k] -> (x_i, y_j, z_k)``, ``x_i = lo + i * voxel``)."""
    R = int(resolution)
    lo, hi = _bounds(bounds)
    voxel = (hi - lo) / (R - 1)
    ax = np.arange(R, dtype=np.float64) * voxel + lo
    return np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1)


def _as_mesh_arrays(verts, faces) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(verts, torch.Tensor):
        verts = verts.detach().cpu().numpy()
    if isinstance(faces, torch.Tensor):
        faces = faces.detach().cpu().numpy()
    v = np.asarray(verts, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    return v, f


def sample_surface(verts, faces, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points drawn uniformly (area-weighted) from the triangle mesh, ``[n, 3]`` float64.

    Deterministic for a given ``seed`` (own ``numpy.random.default_rng`` stream; global RNG
    state untouched). Raises ``ValueError`` for a mesh of zero area when ``n > 0``.
    """
    v, f = _as_mesh_arrays(verts, faces)
    n = int(n)
    if n < 0:
        raise ValueError("n must be >= 0")
    if n == 0:
        return np.zeros((0, 3), dtype=np.float64)
    if len(f) == 0:
        raise ValueError("cannot sample the surface of an empty mesh")
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    total = float(area.sum())
    if not total > 0:
        raise ValueError("cannot sample the surface of a zero-area mesh")
    rng = np.random.default_rng(seed)
    cdf = np.cumsum(area)
    tri = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right")
    tri = np.minimum(tri, len(f) - 1)
    # Uniform barycentric sampling by the square-root trick.
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    w0 = 1.0 - r1
    w1 = r1 * (1.0 - r2)
    w2 = r1 * r2
    return w0[:, None] * a[tri] + w1[:, None] * b[tri] + w2[:, None] * c[tri]


def export_mesh(path: str | PathLike, verts, faces) -> str:
    """Write the mesh to ``path`` (``.ply`` or ``.obj``, chosen by suffix) via trimesh.

    The parent directory must exist. Returns ``str(path)``.
    """
    import trimesh

    p = str(path)
    ext = p.lower().rsplit(".", 1)[-1] if "." in p else ""
    if ext not in ("ply", "obj"):
        raise ValueError(f"export_mesh: unsupported format {ext!r} (use .ply or .obj)")
    v, f = _as_mesh_arrays(verts, faces)
    mesh = trimesh.Trimesh(vertices=v, faces=f, process=False)
    mesh.export(p, file_type=ext)
    return p
