"""Stage ``poses``: world-to-camera poses and intrinsics for the ingested frames.

Sources, first found wins: ``cameras.json`` with per-frame poses, a COLMAP sparse model
(``sparse/`` or ``sparse/0``), a nerfstudio ``transforms.json``; otherwise pycolmap SfM on
the frames (SIFT, exhaustive matching for a handful of frames, sequential for video,
incremental mapping, the largest model kept). pycolmap always gets intrinsics: the ones in
``cameras.json`` when given, else a focal-length prior refined by bundle adjustment, since
pycolmap 4.2.1 crashed on this CPU (in poselib's shared-focal relative pose) when the focal
length was unknown. COLMAP's own log goes to ``colmap/colmap.log``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

import dist_core as dc

from ..console import native_output_to
from ..errors import InputError
from ..formats import CAMERAS, finite_array, read_cameras, read_frame_index, read_json, write_cameras
from .contract import StageResult, cached, input_text, settings_hash

NAME = "poses"
KEY_FIGURE = "frames_used"


def from_cameras_json(path: Path, known: set[str], scale: float, source_size: list[int]):
    """Per-frame (K, R, t) from a cameras.json with poses, or intrinsics only (None poses).
    ``known``: every input frame's name; frames thinned out by ingest may be named. Its
    width and height must be the input frames' ``source_size`` [W, H]: K refers to them."""
    cf = read_cameras(path, known)
    if [cf.width, cf.height] != list(source_size):
        raise InputError(path, f"is for {cf.width}x{cf.height} images, the frames are {source_size[0]}x{source_size[1]}")
    if not cf.posed:
        return cf.K * scale, None
    return cf.K * scale, {n: (cf.Ks[i] * scale, cf.R[i], cf.t[i]) for i, n in enumerate(cf.names)}


def from_nerfstudio(path: Path, known: set[str], scale: float):
    """nerfstudio's camera-to-world in OpenGL axes (y up, z back) -> OpenCV world-to-camera."""
    doc = read_json(path)
    by_stem = {}
    for f in doc.get("frames", []):
        if not isinstance(f, dict) or "file_path" not in f or "transform_matrix" not in f:
            raise InputError(path, "each frame needs 'file_path' and 'transform_matrix'")
        c2w = finite_array(f["transform_matrix"], (4, 4), path, "transform_matrix")
        c2w[:3, 1:3] *= -1
        R = c2w[:3, :3].T
        K = finite_array([f.get(k, doc.get(k)) for k in ("fl_x", "fl_y", "cx", "cy")], (4,), path,
                         f"intrinsics (fl_x, fl_y, cx, cy) of {f['file_path']}")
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


def run_colmap(cfg, workdir: Path, names: list[str], size: tuple[int, int], K_known, images: str = "frames"):
    """pycolmap SfM on the frames in ``workdir/images`` of ``size`` (W, H), with intrinsics
    ``K_known`` [4] at that size or a guess -> (poses by name, K at that size; points [P, 3])."""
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
        pycolmap.extract_features(db, workdir / images, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                                  extraction_options=extraction)
        if len(names) <= cfg.poses.exhaustive_max:
            pycolmap.match_exhaustive(db, matching_options=matching, verification_options=verification)
        else:
            pycolmap.match_sequential(db, matching_options=matching, verification_options=verification,
                                      pairing_options=pycolmap.SequentialPairingOptions(overlap=cfg.poses.overlap))
        models = pycolmap.incremental_mapping(db, workdir / images, col / "sparse", options=opts)
    if not models:
        raise InputError(workdir / "colmap", "COLMAP reconstructed no model (too little texture or overlap?)")
    rec = max(models.values(), key=lambda m: m.num_reg_images())
    rec.write(str(col / "sparse"))
    pts = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    return _model_poses(rec, names, 1.0), pts


def _poses(cfg, workdir: Path, index, known: set[str]) -> dict:
    src, names, scale = Path(cfg.input), index.names, index.scale
    K_known, poses, pts, source = None, None, None, None
    if (src / CAMERAS).exists():
        K_known, poses = from_cameras_json(src / CAMERAS, known, scale, index.source_size)
        source = "given" if poses else None
    if poses is None:
        model = next((d for d in (src / "sparse" / "0", src / "sparse") if (d / "images.bin").exists()
                      or (d / "images.txt").exists()), None)
        if model is not None:
            import pycolmap

            poses, source = _model_poses(pycolmap.Reconstruction(str(model)), names, scale), "colmap_model"
        elif (src / "transforms.json").exists():
            poses, source = from_nerfstudio(src / "transforms.json", known, scale), "nerfstudio"
        elif not index.colour:
            raise InputError(src, "no colour frames for COLMAP (depth or masks alone): give the poses in cameras.json")
        else:  # on the larger frames ingest kept for features, if any; K scaled to and fro
            f = index.sfm_scale / scale if index.sfm_scale else 1.0
            poses, pts = run_colmap(cfg, workdir, names, index.sfm_size, None if K_known is None else K_known * f,
                                    index.sfm_dir)
            poses = {n: (K / f, R, t) for n, (K, R, t) in poses.items()}
            source = "colmap"
    used = [n for n in names if n in poses]
    dropped = [n for n in names if n not in poses]
    need = cfg.poses.min_frames if source == "colmap" else 1  # SfM needs several; known poses one
    if len(used) < need:
        where = workdir / "colmap" if source == "colmap" else src
        raise InputError(where, f"only {len(used)} of {len(names)} frames have poses ({source}); at least {need} needed")
    f64 = lambda k: torch.tensor(np.stack([poses[n][k] for n in used]), dtype=torch.float64)  # noqa: E731
    write_cameras(workdir / CAMERAS, dc.Camera(f64(0), f64(1), f64(2), (index.height, index.width)), used, source)
    if pts is not None:
        np.save(workdir / "points3D.npy", pts)
    warn = [f"poses: {len(dropped)} of {len(names)} frames have no pose and are left out: "
            f"{', '.join(dropped[:8])}{' ...' if len(dropped) > 8 else ''}"] if dropped else []
    return {"poses_source": source, "frames_used": len(used), "dropped": dropped,
            "points3D": 0 if pts is None else len(pts), "warnings": warn}


def run(cfg, workdir: Path, progress=None) -> StageResult:
    """Reads ``frames.json`` and the input's ``cameras.json`` / COLMAP model /
    ``transforms.json`` (or the frames, for SfM); writes ``cameras.json`` (K scaled to the
    ingested frames, ``source`` saying where the poses came from) and, from SfM,
    ``colmap/`` and ``points3D.npy`` [P, 3]."""
    workdir = Path(workdir)
    index = read_frame_index(workdir)
    src = Path(cfg.input)
    inputs = [p for p in (src / CAMERAS, src / "transforms.json") if p.exists()]
    key = settings_hash(cfg.poses, input_text(workdir, "frames.json", "ingest"), [p.read_text() for p in inputs])
    known = set(index.input_names)
    return cached(workdir, NAME, key, [CAMERAS], lambda: _poses(cfg, workdir, index, known))
