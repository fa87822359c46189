"""Stage ``evaluate``: metrics against ``gt/`` when present, and the report.

COLMAP's world frame is arbitrary, so the estimated world is first mapped to the true world
by the similarity that best fits the estimated camera centres to the true ones (Umeyama),
then to the canonical frame by the inverse of the true similarity; Chamfer (x1000, DESIGN.md
protocol, 30,000 points a side) is taken there against ``gt/mesh_canonical.ply``. The
camera-centre residual of that fit is reported too. Writes ``report.json`` and ``report.md``.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh
from omegaconf import OmegaConf

import dist_core as dc

from .prior import prior_ref
from .stage import STAGES, read_json, write_json


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """s, R, t minimising |dst - (s R src + t)|^2 over points [N, 3] (Umeyama 1991)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(xd.T @ xs / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / xs.var(0).sum())
    return s, R, mu_d - s * R @ mu_s


def _centres(doc: dict) -> dict[str, np.ndarray]:
    return {f["name"]: -np.asarray(f["R"]).T @ np.asarray(f["t"]) for f in doc["frames"]}


def chamfer_vs_gt(workdir: Path, gt: Path, n_points: int, seed: int) -> dict:
    est_world = trimesh.load(workdir / "mesh.ply", force="mesh")
    est = _centres(read_json(workdir / "cameras.json"))
    true = _centres(read_json(gt / "cameras.json"))
    common = sorted(set(est) & set(true))
    A = np.array([est[n] for n in common])
    B = np.array([true[n] for n in common])
    s, R, t = umeyama(A, B)
    resid = np.linalg.norm((s * A @ R.T + t) - B, axis=1)
    g = read_json(gt / "sim3.json")
    gs, gR, gt_t = float(g["scale"]), np.asarray(g["R"]), np.asarray(g["t"])
    v = (s * np.asarray(est_world.vertices) @ R.T + t - gt_t) @ gR / gs  # est world -> true world -> canonical
    gt_mesh = trimesh.load(gt / "mesh_canonical.ply", force="mesh")
    if len(est_world.faces) == 0:
        return {"chamfer_x1000": None, "camera_centre_rmse": float(np.sqrt((resid ** 2).mean())), "note": "empty mesh"}
    cd = dc.chamfer_meshes(v, np.asarray(est_world.faces), np.asarray(gt_mesh.vertices), np.asarray(gt_mesh.faces),
                           n_points=n_points, seed=seed)
    scene_scale = float(np.linalg.norm(B - B.mean(0), axis=1).mean())
    return {"chamfer_x1000": 1000 * cd, "camera_centre_rmse": float(np.sqrt((resid ** 2).mean())),
            "camera_centre_rmse_relative": float(np.sqrt((resid ** 2).mean()) / scene_scale),
            "cameras_compared": len(common), "umeyama_scale": s}


def run(cfg, workdir: Path, timings: dict) -> dict:
    workdir = Path(workdir)
    gt = Path(cfg.input) / "gt"
    metrics = chamfer_vs_gt(workdir, gt, cfg.evaluate.n_points, cfg.seed) if (gt / "mesh_canonical.ply").exists() else {"chamfer_x1000": None}
    done = {s: read_json(workdir / f"{s}.done.json") for s in STAGES if (workdir / f"{s}.done.json").exists()}
    report = {
        **metrics,
        "stages": {s: {"seconds": round(timings.get(s) or 0.0, 2), "skipped": timings.get(s) is None,
                       **{k: v for k, v in done.get(s, {}).items() if k != "key"}} for s in STAGES},
        "settings": OmegaConf.to_container(cfg, resolve=True),
        "frames_used": done.get("poses", {}).get("frames_used"),
        "poses_source": done.get("poses", {}).get("poses_source"),
        "mesh": str(workdir / "mesh.ply"),
    }
    write_json(workdir / "report.json", report)
    lines = ["# dist-recon report", "", f"input: `{cfg.input}`  prior: `{prior_ref(cfg)}`", "",
             f"- Chamfer x1000 (canonical, vs gt): {_fmt(report['chamfer_x1000'])}",
             f"- camera-centre RMSE after similarity fit: {_fmt(metrics.get('camera_centre_rmse'))}",
             f"- frames used: {report['frames_used']} (poses: {report['poses_source']})",
             f"- mesh: `{report['mesh']}`", "", "| stage | seconds | summary |", "|---|---|---|"]
    for s, v in report["stages"].items():
        extra = ", ".join(f"{k}={json.dumps(x)}" for k, x in v.items() if k not in ("seconds", "skipped"))
        lines.append(f"| {s} | {v['seconds']}{' (done before)' if v['skipped'] else ''} | {extra} |")
    lines += ["", "Overlays: `overlays/` (green: rendered silhouette, red: mask outline); previews: `optim/previews/`."]
    (workdir / "report.md").write_text("\n".join(lines) + "\n")
    return report


def _fmt(v):
    return "n/a" if v is None else f"{v:.4g}"
