"""Stage ``evaluate``: metrics against ``gt/`` when present, and the report.

COLMAP's world frame is arbitrary, so the estimated world is first mapped to the true world
by the similarity that best fits the estimated camera centres (the refined ones where
optimize refined them) to the true ones (Umeyama), then to the canonical frame by the inverse
of the true similarity; Chamfer (x1000, docs/conventions.md, 30,000 points a side) is taken
there against ``gt/mesh_canonical.ply``. The camera-centre residual of that fit is reported
too; given cameras (e.g. perturbed, refined by optimize) are compared with the true ones
camera by camera (``camera_errors``). Always runs: it is cheap, and the report says what
this run did.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

import dist_core as dc

from ..errors import InputError
from ..formats import CAMERAS, read_cameras, read_fit_log, read_mesh, read_run_log, read_similarity, stage_cameras, write_report
from .contract import StageResult, done_summary

NAME = "evaluate"
KEY_FIGURE = "chamfer_x1000"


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


def _centres(cams: dc.Camera, names: list[str]) -> dict[str, np.ndarray]:
    return dict(zip(names, cams.centers.double().numpy()))


def chamfer_vs_gt(workdir: Path, gt: Path, n_points: int, seed: int) -> dict:
    est_verts, est_faces = read_mesh(workdir / "mesh.ply")
    est = _centres(*stage_cameras(workdir, refined=True))
    true_cams = read_cameras(gt / CAMERAS)
    true = _centres(true_cams.camera(), true_cams.names)
    common = sorted(set(est) & set(true))
    A = np.array([est[n] for n in common]).reshape(-1, 3)
    B = np.array([true[n] for n in common]).reshape(-1, 3)
    if len(common) >= 3:
        s, R, t = umeyama(A, B)
    elif common and read_cameras(workdir / CAMERAS).source == "given":
        s, R, t = 1.0, np.eye(3), np.zeros(3)  # one or two given views: already in the truth's world
    else:  # a similarity needs three camera centres
        raise InputError(gt / CAMERAS, f"names {len(common)} of the {len(est)} reconstructed frames; "
                                       f"at least 3 are needed to compare with the truth")
    rmse = float(np.sqrt((np.linalg.norm((s * A @ R.T + t) - B, axis=1) ** 2).mean()))
    g = read_similarity(gt / "sim3.json")
    v = (s * est_verts @ R.T + t - g.t) @ g.R / g.scale  # est world -> true world -> canonical
    gt_verts, gt_faces = read_mesh(gt / "mesh_canonical.ply")
    if len(est_faces) == 0:
        return {"chamfer_x1000": None, "camera_centre_rmse": rmse, "note": "empty mesh"}
    acc, comp = dc.chamfer_meshes(v, est_faces, gt_verts, gt_faces, n_points=n_points, seed=seed, parts=True)
    cd = acc + comp
    scene_scale = float(np.linalg.norm(B - B.mean(0), axis=1).mean()) or float(np.linalg.norm(B, axis=1).mean())
    return {"chamfer_x1000": 1000 * cd, "chamfer_acc_x1000": 1000 * acc, "chamfer_comp_x1000": 1000 * comp,
            "camera_centre_rmse": rmse, "camera_centre_rmse_relative": rmse / scene_scale,
            "cameras_compared": len(common), "umeyama_scale": s}


def camera_errors(workdir: Path, gt: Path) -> dict | None:
    """Given (e.g. noisy) cameras against ``gt/cameras.json``, before and after optimize
    (its refined cameras; the same ones without ``refine_cameras``): per camera, the rotation
    error in degrees and the camera-centre error relative to the true camera's distance from
    the object (``gt/sim3.json``'s centre). None for COLMAP's poses (another world frame)."""
    if not (gt / CAMERAS).exists() or read_cameras(workdir / CAMERAS).source != "given":
        return None
    true_f = read_cameras(gt / CAMERAS)
    true = dict(zip(true_f.names, zip(true_f.R, true_f.camera().centers.numpy())))
    centre = read_similarity(gt / "sim3.json").t
    out = {}
    for when, refined in (("before", False), ("after", True)):
        cams, names = stage_cameras(workdir, refined=refined)
        rot, trans, out["names"] = [], [], []
        for name, R, C in zip(names, cams.R.numpy(), cams.centers.numpy()):
            if name not in true:
                continue
            out["names"].append(name)
            Rt, Ct = true[name]
            cos = (np.trace(R @ Rt.T) - 1) / 2
            rot.append(float(np.degrees(np.arccos(np.clip(cos, -1, 1)))))
            trans.append(float(np.linalg.norm(C - Ct) / np.linalg.norm(Ct - centre)))
        out[f"rot_err_{when}"], out[f"trans_err_{when}"] = rot, trans
    return out


def _markdown(cfg, report: dict, metrics: dict, workdir: Path, pictures: list[Path]) -> str:
    lines = ["# dist-recon report", "", f"input: `{cfg.input}`  prior: `{cfg.prior_ref}`", "",
             f"- Chamfer x1000 (canonical, vs gt): {_fmt(report['chamfer_x1000'])}"
             + (f" (accuracy {_fmt(metrics['chamfer_acc_x1000'])} + completeness {_fmt(metrics['chamfer_comp_x1000'])})"
                if metrics.get("chamfer_acc_x1000") is not None else ""),
             f"- camera-centre RMSE after similarity fit: {_fmt(metrics.get('camera_centre_rmse'))}",
             *([f"- given cameras against gt/ (median): rotation {_fmt(metrics['median_rot_err_before'])} -> "
                f"{_fmt(metrics['median_rot_err_after'])} degrees, centre {_fmt(metrics['median_trans_err_before'])} -> "
                f"{_fmt(metrics['median_trans_err_after'])} of the camera distance"] if "cameras" in metrics else []),
             f"- frames used: {report['frames_used']} (poses: {report['poses_source']})",
             f"- mesh: `{report['mesh']}`"]
    lines += [f"- warning: {w}" for v in report["stages"].values() for w in v.get("warnings", [])]
    lines += ["", "| stage | seconds | summary |", "|---|---|---|"]
    for s, v in report["stages"].items():
        extra = ", ".join(f"{k}={json.dumps(x)}" for k, x in v.items() if k not in ("seconds", "skipped"))
        lines.append(f"| {s} | {v['seconds']}{' (done before)' if v['skipped'] else ''} | {extra} |")
    lines += ["", "## Pictures", ""]
    lines += [f"![{p.stem}]({p.relative_to(workdir)})" for p in pictures]
    lines += ["", "Overlays (green: the fit's silhouette, red: the mask's outline), "
              + ("the estimated masks (green), " if any(p.stem == "masks_estimated" for p in pictures) else "")
              + "the loss and silhouette IoU per step, and the mesh (canonical frame) from three sides. "
              "Previews during the fit: `optim/previews/`."]
    return "\n".join(lines) + "\n"


def _pictures(workdir: Path) -> list[Path]:
    """report/: the fit's curves and three views of the mesh, plus the export's overlays."""
    import cv2

    from ..pictures import BACK_LEFT, FRONT_RIGHT, SIDE, fit_curves, shade

    out = workdir / "report"
    out.mkdir(exist_ok=True)
    made = sorted((workdir / "overlays").glob("*.png"))[:3]
    if (workdir / "observe" / "masks_estimated.png").exists():  # observe estimated the masks
        made.append(workdir / "observe" / "masks_estimated.png")
    rows = read_fit_log(workdir)
    if rows:
        fit_curves(rows, out / "curves.png")
        made.append(out / "curves.png")
    mesh = workdir / "mesh_canonical.ply"
    if mesh.exists():
        v, f = read_mesh(mesh)
        views = np.concatenate([shade(v, f, 200, eye) for eye in (FRONT_RIGHT, BACK_LEFT, SIDE)], 1)
        cv2.imwrite(str(out / "mesh_views.png"), np.clip(views * 255, 0, 255).astype(np.uint8))
        made.append(out / "mesh_views.png")
    return made


def run(cfg, workdir: Path, progress=None) -> StageResult:
    """Reads ``mesh.ply``, the (refined) cameras, every stage's done marker, ``run.json``,
    ``optim/log.csv``, ``overlays/`` and the input's ``gt/``; writes ``report.json``,
    ``report.md`` and its pictures in ``report/``."""
    from . import REGISTRY  # the stages before this one, in order

    t0 = time.perf_counter()
    workdir = Path(workdir)
    gt = Path(cfg.input) / "gt"
    metrics = chamfer_vs_gt(workdir, gt, cfg.evaluate.n_points, cfg.seed) if (gt / "mesh_canonical.ply").exists() \
        else {"chamfer_x1000": None}
    cameras = camera_errors(workdir, gt)
    if cameras:
        metrics["cameras"] = cameras
        for k in ("rot_err_before", "rot_err_after", "trans_err_before", "trans_err_after"):
            metrics[f"median_{k}"] = float(np.median(cameras[k])) if cameras[k] else None
    this_run = read_run_log(workdir).get("stages", {})
    stages = {}
    for st in REGISTRY:
        if st.NAME == NAME:
            continue
        now = this_run.get(st.NAME, {})
        stages[st.NAME] = {"seconds": round(now.get("seconds", 0.0), 2), "skipped": not now.get("ran", False),
                           **{k: v for k, v in (done_summary(workdir, st.NAME) or {}).items() if k != "seconds"}}
    poses = stages.get("poses", {})
    report = {
        **metrics,
        "stages": stages,
        "settings": dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else dict(cfg),
        "frames_used": poses.get("frames_used"),
        "poses_source": poses.get("poses_source"),
        "mesh": str(workdir / "mesh.ply"),
        "threads": torch.get_num_threads(),
    }
    pictures = _pictures(workdir) if cfg.evaluate.pictures else []
    write_report(workdir, report, _markdown(cfg, report, metrics, workdir, pictures))
    return StageResult(NAME, {"chamfer_x1000": report["chamfer_x1000"]}, True, time.perf_counter() - t0)


def _fmt(v):
    return "n/a" if v is None else f"{v:.4g}"
