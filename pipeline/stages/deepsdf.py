"""The optimize stage's ``method=deepsdf``: DeepSDF's code fit to back-projected depth.

The sparse-depth baseline of DIST's paper (Park et al. 2019, shape completion): every depth
pixel of every view is lifted to its 3D point with the given, metric cameras and mapped to the
canonical frame by the start similarity (``init.json``, which stays fixed); the point is a
sample at SDF 0, a point ``eta`` in front of it along the viewing ray one at +eta (free
space, seen through) and a point ``eta`` behind one at -eta. The code is then fitted with
DeepSDF's reconstruction protocol (``pipeline.priors.fit.reconstruct``: Adam, the rate x0.1
at half, code init N(0, std^2), clamped L1 plus the code prior). Masks and colour are not used.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from ..config import torch_device
from ..errors import InputError
from ..formats import CAMERAS, REFINED_CAMERAS, read_cameras, read_init, write_fit_log, write_result
from ..priors.config import EvalConfig
from ..priors.fit import reconstruct
from ..priors.load import load_prior
from .observe import observations


def depth_samples(cams, depth: np.ndarray, sim, eta: float) -> tuple[np.ndarray, np.ndarray, int]:
    """SDF samples of the depth [B, H, W] (z-depth, 0 = missing) seen by ``cams`` (world) in
    the canonical frame of ``sim`` (a formats.Similarity): (pos [P, 4] rows x, y, z, +eta: the
    points in front; neg [2P, 4]: the points themselves at 0 and those behind at -eta; P: the
    depth points; the first P rows of neg are the points, the rest those behind)."""
    B, H, W = depth.shape
    pos, on, behind = [], [], []
    for b in range(B):
        rows, cols = np.nonzero(depth[b] > 0)
        if not len(rows):
            continue
        uv = torch.tensor(np.stack([cols + 0.5, rows + 0.5], -1)[None], dtype=torch.float64)
        o, d, dz = cams[[b]].rays(uv)
        o, d, dz = o[0].double().numpy(), d[0].double().numpy(), dz[0].double().numpy()
        x = o + (depth[b][rows, cols] / dz)[:, None] * d  # z-depth -> distance along the ray
        xc = (x - sim.t) @ sim.R / sim.scale  # world -> canonical
        dc_ = d @ sim.R  # the ray's direction in the canonical frame (unit: R is a rotation)
        e = np.full((len(xc), 1), eta)
        pos.append(np.concatenate([xc - eta * dc_, e], 1))
        on.append(np.concatenate([xc, 0 * e], 1))
        behind.append(np.concatenate([xc + eta * dc_, -e], 1))
    if not pos:
        return np.zeros((0, 4), np.float32), np.zeros((0, 4), np.float32), 0
    p = np.concatenate(pos).astype(np.float32)
    return p, np.concatenate(on + behind).astype(np.float32), len(p)


def fit(cfg, workdir: Path, progress=None) -> dict:
    """Fit the code; writes ``optim/result.json`` (the code and the fixed similarity)."""
    t0 = time.perf_counter()
    posed = read_cameras(workdir / CAMERAS)
    _, depth = observations(workdir)
    if depth is None:
        raise InputError(Path(cfg.input), "method=deepsdf fits the code to depth points: the input has no depth/")
    if posed.source == "colmap":
        raise InputError("method", "deepsdf needs metric depth in the cameras' world: given cameras, not COLMAP's")
    init = read_init(workdir)
    pos, neg, n = depth_samples(posed.camera(torch.float64), depth, init.sim, cfg.deepsdf.eta)
    if n == 0:
        raise InputError(workdir / "observe" / "depth.npy", "no depth point lies in any frame")
    prior = load_prior(cfg.prior_ref, torch_device(cfg))
    d = cfg.deepsdf
    ecfg = EvalConfig(iters=d.iters, lr=d.lr, samples_per_iter=d.samples_per_iter, code_init_std=d.code_init_std,
                      code_reg=d.code_reg, bf16=d.bf16)
    code, losses = reconstruct(prior, pos, neg, ecfg, seed=cfg.seed)
    if progress:
        progress(d.iters, d.iters, f"loss {losses[-1]:.4f}")
    (workdir / "optim").mkdir(exist_ok=True)
    (workdir / REFINED_CAMERAS).unlink(missing_ok=True)  # from an earlier run with refine_cameras
    write_fit_log(workdir, [{"iter": i, "loss": v} for i, v in enumerate(losses)])
    write_result(workdir, code, init.sim, method="deepsdf", iters=d.iters, final_loss=losses[-1], depth_points=n,
                 eta=d.eta, used_depth=True, seconds=round(time.perf_counter() - t0, 2))
    return {"method": "deepsdf", "iters": d.iters, "final_loss": losses[-1], "depth_points": n, "used_depth": True,
            "mean_iou": None}
