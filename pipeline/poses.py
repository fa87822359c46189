"""Stage ``poses``: world-to-camera poses and intrinsics for the ingested frames.

Sources, first found wins: ``cameras.json`` with per-frame poses, a COLMAP sparse model
(``sparse/`` or ``sparse/0``), a nerfstudio ``transforms.json``; otherwise pycolmap SfM on
the frames (SIFT, exhaustive matching for a handful of frames, sequential for video,
incremental mapping, the largest model kept). pycolmap always gets intrinsics: the ones in
``cameras.json`` when given, else a focal-length prior refined by bundle adjustment, since
pycolmap 4.2.1 crashed here with an unknown focal length (REFERENCE.md). COLMAP's own log goes
to ``colmap/colmap.log``.

Writes ``cameras.json`` (schema of ``pipeline.sim``; K scaled to the ingested frames) and, from
SfM, ``points3D.npy`` [P, 3] for the alignment stage.
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np

from .stage import InputError, is_done, mark_done, native_output_to, read_json, settings_hash, write_json


def _frames(workdir: Path) -> tuple[dict, list[str], set[str]]:
    """frames.json, the kept frame names, and every input frame's name (kept or thinned out)."""
    doc = read_json(workdir / "frames.json")
    names = [f["name"] for f in doc["frames"]]
    return doc, names, set(doc.get("input_names", names))


def _check_matrix(v, shape, path, what):
    a = np.asarray(v, dtype=np.float64)
    if a.shape != shape or not np.isfinite(a).all():
        raise InputError(path, f"{what} must be a finite {'x'.join(map(str, shape))} array")
    return a


def from_cameras_json(path: Path, known: set[str], scale: float):
    """Per-frame (K, R, t) from a cameras.json with poses, or intrinsics only (None poses).
    ``known``: every input frame's name; frames thinned out by ingest may be named."""
    doc = read_json(path)
    try:
        K = _check_matrix(doc["K"], (4,), path, "K")
        frames = doc.get("frames")
    except (KeyError, TypeError):
        raise InputError(path, "needs 'width', 'height' and 'K' = [fx, fy, cx, cy]") from None
    if K[0] <= 0 or K[1] <= 0:
        raise InputError(path, f"degenerate intrinsics K = {K.tolist()} (fx, fy must be positive)")
    if not frames:
        return K * scale, None
    poses = {}
    for f in frames:
        if not isinstance(f, dict) or "name" not in f or "R" not in f or "t" not in f:
            raise InputError(path, "each frame needs 'name', 'R' (3x3) and 't' (3)")
        name = str(f["name"])
        if name not in known:
            raise InputError(path, f"names frame {name!r}, which is not among the input frames")
        Ki = _check_matrix(f.get("K", K), (4,), path, f"K of frame {name}") * scale
        poses[name] = (Ki, _check_matrix(f["R"], (3, 3), path, f"R of frame {name}"),
                       _check_matrix(f["t"], (3,), path, f"t of frame {name}"))
    return K * scale, poses


def from_nerfstudio(path: Path, known: set[str], scale: float):
    """nerfstudio's camera-to-world in OpenGL axes (y up, z back) -> OpenCV world-to-camera."""
    doc = read_json(path)
    by_stem = {}
    for f in doc.get("frames", []):
        c2w = _check_matrix(f["transform_matrix"], (4, 4), path, "transform_matrix")
        c2w[:3, 1:3] *= -1
        R = c2w[:3, :3].T
        K = np.array([f.get("fl_x", doc.get("fl_x")), f.get("fl_y", doc.get("fl_y")),
                      f.get("cx", doc.get("cx")), f.get("cy", doc.get("cy"))], dtype=np.float64)
        by_stem[Path(f["file_path"]).stem] = (K * scale, R, -R @ c2w[:3, 3])
    unknown = set(by_stem) - known
    if unknown:
        raise InputError(path, f"names frame {sorted(unknown)[0]!r}, which is not among the input frames")
    return by_stem


def _model_poses(rec, names: list[str], scale: float):
    by_name = {Path(n).stem: n for n in names}
    poses = {}
    for img in rec.images.values():
        stem = Path(img.name).stem
        if stem not in by_name or not img.has_pose:
            continue
        Kc = np.asarray(rec.cameras[img.camera_id].calibration_matrix())
        fx, fy, cx, cy = Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2]
        T = img.cam_from_world().matrix()
        poses[stem] = (np.array([fx, fy, cx, cy]) * scale, np.asarray(T[:3, :3]), np.asarray(T[:3, 3]))
    return poses


def run_colmap(cfg, workdir: Path, names: list[str], size: tuple[int, int], K_known):
    """pycolmap SfM on workdir/frames -> (poses by name, points [P, 3])."""
    import pycolmap

    col = workdir / "colmap"
    if col.exists():
        for p in sorted(col.rglob("*"), reverse=True):
            p.unlink() if p.is_file() else p.rmdir()
    col.mkdir(parents=True, exist_ok=True)
    # glog: everything to colmap/colmap.log.<timestamp>, only errors to the terminal.
    pycolmap.logging.logtostderr = False
    pycolmap.logging.alsologtostderr = False
    pycolmap.logging.stderrthreshold = 2
    pycolmap.logging.set_log_destination(pycolmap.logging.INFO, str(col / "colmap.log."))
    W, H = size
    K = K_known if K_known is not None else np.array([cfg.poses.focal_prior * max(W, H)] * 2 + [W / 2, H / 2])
    reader = pycolmap.ImageReaderOptions(camera_model="PINHOLE", camera_params=",".join(f"{v:.6f}" for v in K))
    db = col / "database.db"
    # A fixed seed and one thread for extraction, matching and mapping: the same frames give
    # the same poses on every run (with threads, the demo's camera centres moved by ~0.2 units
    # between two runs and its Chamfer x1000 went from 0.90 to 1.54).
    pycolmap.set_random_seed(int(cfg.seed))
    threads = int(cfg.poses.threads)
    opts = pycolmap.IncrementalPipelineOptions(ba_refine_focal_length=K_known is None, ba_refine_principal_point=False,
                                               ba_refine_extra_params=False, random_seed=int(cfg.seed),
                                               num_threads=threads)
    extraction = pycolmap.FeatureExtractionOptions(num_threads=threads)
    matching = pycolmap.FeatureMatchingOptions(num_threads=threads)
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = int(cfg.seed)
    with native_output_to(col / "colmap.native.log"):
        pycolmap.extract_features(db, workdir / "frames", camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=extraction)
        if len(names) <= cfg.poses.exhaustive_max:
            pycolmap.match_exhaustive(db, matching_options=matching, verification_options=verification)
        else:
            pycolmap.match_sequential(db, matching_options=matching, verification_options=verification,
                                      pairing_options=pycolmap.SequentialPairingOptions(overlap=cfg.poses.overlap))
        models = pycolmap.incremental_mapping(db, workdir / "frames", col / "sparse", options=opts)
    if not models:
        raise InputError(workdir / "colmap", "COLMAP reconstructed no model (too little texture or overlap?)")
    rec = max(models.values(), key=lambda m: m.num_reg_images())
    rec.write(str(col / "sparse"))
    pts = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    return _model_poses(rec, names, 1.0), pts


def run(cfg, workdir: Path) -> dict:
    workdir = Path(workdir)
    frames_doc, names, known = _frames(workdir)
    src = Path(cfg.input)
    scale = frames_doc["scale"]
    size = (frames_doc["width"], frames_doc["height"])
    inputs = [p for p in (src / "cameras.json", src / "transforms.json") if p.exists()]
    key = settings_hash(cfg.poses, frames_doc, [p.read_text() for p in inputs])
    if (done := is_done(workdir, "poses", key)) and (workdir / "cameras.json").exists():
        return done
    K_known, poses, pts, source = None, None, None, None
    if (src / "cameras.json").exists():
        K_known, poses = from_cameras_json(src / "cameras.json", known, scale)
        source = "given" if poses else None
    if poses is None:
        model = next((d for d in (src / "sparse" / "0", src / "sparse") if (d / "images.bin").exists()
                      or (d / "images.txt").exists()), None)
        if model is not None:
            import pycolmap

            poses, source = _model_poses(pycolmap.Reconstruction(str(model)), names, scale), "colmap_model"
        elif (src / "transforms.json").exists():
            poses, source = from_nerfstudio(src / "transforms.json", known, scale), "nerfstudio"
        else:
            poses, pts = run_colmap(cfg, workdir, names, size, K_known)
            source = "colmap"
    used = [n for n in names if n in poses]
    dropped = [n for n in names if n not in poses]
    if dropped:
        warnings.warn(f"poses: {len(dropped)} of {len(names)} frames have no pose and are dropped: {dropped[:5]}")
    if len(used) < cfg.poses.min_frames:
        where = workdir / "colmap" if source == "colmap" else src
        raise InputError(where, f"only {len(used)} of {len(names)} frames have poses ({source}); "
                                f"at least {cfg.poses.min_frames} needed")
    write_json(workdir / "cameras.json", {
        "width": size[0], "height": size[1], "K": poses[used[0]][0].tolist(), "source": source,
        "frames": [{"name": n, "K": poses[n][0].tolist(), "R": poses[n][1].tolist(), "t": poses[n][2].tolist()}
                   for n in used],
    })
    if pts is not None:
        np.save(workdir / "points3D.npy", pts)
    return mark_done(workdir, "poses", key, {"poses_source": source, "frames_used": len(used),
                                              "dropped": dropped, "points3D": 0 if pts is None else len(pts)})


def load_cameras(workdir: Path, dtype=None):
    """The stage's cameras.json -> (dist_core Camera [B], frame names)."""
    import torch

    from dist_core import Camera

    doc = json.loads((Path(workdir) / "cameras.json").read_text())
    fr = doc["frames"]
    cams = Camera(torch.tensor([f["K"] for f in fr], dtype=torch.float64), torch.tensor([f["R"] for f in fr], dtype=torch.float64),
                  torch.tensor([f["t"] for f in fr], dtype=torch.float64), (doc["height"], doc["width"]))
    return (cams if dtype is None else cams.to(dtype=dtype)), [f["name"] for f in fr]
