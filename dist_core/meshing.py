"""Surface extraction from signed distance fields, surface sampling and mesh export.

A field is any callable ``points [P, 3] float tensor -> sdf [P]`` (or ``[P, 1]``),
negative inside, positive outside (the :class:`dist_core.field.Field` protocol).

``marching_cubes`` samples the field on the regular grid ``lo + i * voxel``,
``i = 0 .. resolution - 1``, ``voxel = (hi - lo) / (resolution - 1)`` on every axis, and
maps skimage's index-space vertices back with exactly the same formula (DeepSDF's
reference code divided indices by ``resolution`` instead, shifting meshes by up to one
voxel).

Empty-space skipping (``skip_empty=True``) refines lattices of the grid from coarse to fine
(strides 2^k, ..., 2, 1) and evaluates only the grid points whose sign it cannot prove. A
value ``f(c)`` with ``L`` the Lipschitz bound (1 for a true distance field) proves every grid
point ``p`` within ``r(c) = |f(c) - level| / L`` (index units, less a float margin) to have
the sign of ``f(c) - level``, with the weaker bound ``r(c) - |p - c|`` of its own. A new point
of a lattice takes the best bound its enclosing cell of the coarser lattice gives (the cell's
corners are equidistant from it); it is evaluated only where that proves nothing. So every
grid point ends either evaluated or with a proven sign, filled with the value ``level +- L * r``
(nonzero, the right sign). A last pass evaluates every corner of every cell whose corners'
signs differ (the cells that emit triangles) that is not evaluated yet.

Then the cells with a sign change see only evaluated values, and every other cell has the
same signs as in the dense volume and emits nothing (Lewiner's ambiguity tests use only a
cell's own corners): for a field that satisfies the bound, and evaluates each point
independently of its batch, the mesh is identical, array for array, to the dense one. Matmul
kernels round the rows of a short or ragged batch differently (measured on CPU with
DeepSDF decoders), so every field call is padded to a multiple of ``_ROWS`` points by
repeating its last point. DeepSDF decoders are only approximately 1-Lipschitz (at best within
the training clamp): pass a larger ``lipschitz`` to be conservative, or ``skip_empty=False``
for the reference.
"""
from __future__ import annotations

import itertools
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
_ROWS = 64  # field calls are padded to a multiple of this many points


def _new_stats(resolution: int) -> dict:
    """Stats dict returned with ``return_stats=True``.

    queries: grid points evaluated (each once; the batch padding is not counted).
    dense_queries: ``resolution ** 3``, the dense grid's cost.
    completed: of ``queries``, the corners of sign-changing cells evaluated by the last pass.
    """
    return {"queries": 0, "dense_queries": int(resolution) ** 3, "completed": 0}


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
            # Always a fresh C-contiguous [m, 3] batch, m a multiple of _ROWS: some kernels
            # (torch.norm over dim 1, matmuls on ragged batches) round differently for other
            # layouts and sizes, and dense and sparse grids must see bitwise-identical values.
            pts = self.world(idx3[s : s + self.chunk]).to(device=self.device, dtype=self.dtype)
            m = pts.shape[0]
            pad = -m % _ROWS
            if pad:
                pts = torch.cat([pts, pts[-1:].expand(pad, 3)])
            val = self.field(pts.contiguous()).reshape(-1)
            if val.shape[0] != pts.shape[0]:
                raise ValueError(
                    f"field returned {tuple(val.shape)} values for {pts.shape[0]} points"
                )
            out[s : s + m] = val[:m].detach().to("cpu", torch.float64).numpy()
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


def _lattice_step(srad: np.ndarray, h: int) -> np.ndarray:
    """Bounds on the lattice of stride ``h`` from the lattice of stride ``2h`` [m, m, m].

    srad holds signed sign-proof radii (index units; 0: nothing proven). Returns the
    [2m-1]^3 array: the old points as they are, each new point the best bound of the corners
    of its enclosing coarse cell (all at the same distance ``h * sqrt(k)`` from it, k the
    number of axes along which it is new)."""
    m = srad.shape[0]
    out = np.zeros((2 * m - 1,) * 3, dtype=np.float32)
    out[::2, ::2, ::2] = srad
    for off in itertools.product((0, 1), repeat=3):
        k = sum(off)
        if not k:
            continue
        # Per axis: both neighbours (new along it) or the point itself (old along it).
        axes = [((slice(0, m - 1), slice(1, m)) if o else (slice(0, m),)) for o in off]
        corners = [srad[c] for c in itertools.product(*axes)]
        d = h * math.sqrt(k)
        pos = np.maximum.reduce(corners) - d
        neg = -np.minimum.reduce(corners) - d
        out[tuple(slice(o, None, 2) for o in off)] = np.where(pos > 0, pos, np.where(neg > 0, -neg, 0))
    return out


def _sparse_volume(ev: _Evaluator, level: float, lipschitz: float, trust: float, stats):
    """Lattice refinement with sign proofs (module docstring); returns the [R, R, R] float32
    volume."""
    R = ev.R
    # Top stride: the coarsest power of two with at least 4 cells per axis. The lattices
    # cover indices 0 .. (n - 1) * stride >= R - 1; points past R - 1 are never evaluated.
    S = 1
    while (R - 1) // (2 * S) >= 4:
        S *= 2
    n = -(-(R - 1) // S) + 1
    unit = lipschitz * ev.voxel * (1.0 + 1e-3)  # |f - level| per index unit of proof
    slack = 1e-5 * max(1.0, abs(ev.lo), abs(ev.lo + (R - 1) * ev.voxel))  # float rounding

    def evaluate(mask: np.ndarray, stride: int, val, srad, exact) -> None:
        idx = np.argwhere(mask)
        if not idx.shape[0]:
            return
        f = ev(torch.from_numpy(idx * stride))
        i, j, k = idx.T
        val[i, j, k] = f
        srad[i, j, k] = np.sign(f - level) * np.maximum(np.minimum(np.abs(f - level), trust) - slack, 0.0) / unit
        exact[i, j, k] = True

    def real(m: int, stride: int) -> np.ndarray:
        ok = np.arange(m) * stride <= R - 1
        return ok[:, None, None] & ok[None, :, None] & ok[None, None, :]

    srad = np.zeros((n,) * 3, dtype=np.float32)
    val = np.zeros((n,) * 3, dtype=np.float32)
    exact = np.zeros((n,) * 3, dtype=bool)
    evaluate(real(n, S), S, val, srad, exact)
    h = S
    while h > 1:
        h //= 2
        srad = _lattice_step(srad, h)
        m = srad.shape[0]
        val2 = np.zeros((m,) * 3, dtype=np.float32)
        val2[::2, ::2, ::2] = val
        exact2 = np.zeros((m,) * 3, dtype=bool)
        exact2[::2, ::2, ::2] = exact
        val, exact = val2, exact2
        # Only unproven signs are evaluated, on every lattice: also evaluating coarse points
        # whose bound was too weak to prove their children's signs cost 2.3x the queries on
        # a DeepSDF decoder at 128^3 (its |f| saturates at the clamp, so exact coarse values
        # prove little more), and 0.85x to 0.9x on the analytic chair.
        evaluate((srad == 0) & ~exact & real(m, h), h, val, srad, exact)

    vol = np.where(exact, val, level + srad * unit)[:R, :R, :R]
    exact = exact[:R, :R, :R]
    # Corners of the cells whose signs differ (the cells that emit triangles) get values.
    above, below = vol > level, vol < level
    cell = lambda a: [a[i : R - 1 + i, j : R - 1 + j, k : R - 1 + k]  # noqa: E731
                      for i, j, k in itertools.product((0, 1), repeat=3)]
    mixed = ~(np.logical_and.reduce(cell(above)) | np.logical_and.reduce(cell(below)))
    corner = np.zeros((R,) * 3, dtype=bool)
    for c in cell(corner):
        c |= mixed
    before = ev.queries
    srad0 = np.zeros_like(vol)
    evaluate(corner & ~exact, 1, vol, srad0, exact)
    stats["completed"] = ev.queries - before
    return vol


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
    lipschitz: float = 1.0,
    trust: float = math.inf,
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
        return_stats: also return a stats dict: ``{"queries", "dense_queries", "completed"}``
            (``queries`` = grid points passed to the field).
        lipschitz: Lipschitz bound assumed by the sign proofs.
        trust: the largest ``|f - level|`` taken as a distance bound. A DeepSDF decoder is
            trained on distances clamped to 0.1 and is no distance beyond: the shipped 6x192
            chair prior has ``|grad f|`` up to 85 where ``f`` is 0.3 to 0.6, and without this
            cap its sparse mesh at 128^3 lost 40% of the dense one's faces. Pass the clamp.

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
    if not trust > 0:
        raise ValueError("trust must be > 0")
    lo, hi = _bounds(bounds)
    voxel = (hi - lo) / (R - 1)
    level = float(level)
    dev = _resolve_device(field, device)
    ev = _Evaluator(field, R, lo, voxel, chunk, dev, dtype)
    stats = _new_stats(R)

    with torch.no_grad():
        if skip_empty:
            vol = _sparse_volume(ev, level, float(lipschitz), float(trust), stats)
        else:
            vol = _dense_volume(ev)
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
