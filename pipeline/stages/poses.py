"""Stage ``poses``: world-to-camera poses and intrinsics for the ingested frames.

Sources, first found wins: ``cameras.json`` with per-frame poses, a COLMAP sparse model
(``sparse/`` or ``sparse/0``), a nerfstudio ``transforms.json``; otherwise pycolmap SfM on
the frames (SIFT, exhaustive matching for a handful of frames, sequential for video,
incremental mapping, the largest model kept, frames far off its others' reprojection error
dropped). pycolmap always gets intrinsics: the ones in
``cameras.json`` when given, else a focal-length prior refined by bundle adjustment, since
pycolmap 4.2.1 crashed on this CPU (in poselib's shared-focal relative pose) when the focal
length was unknown. COLMAP's own log goes to ``colmap/colmap.log``.

Lens distortion (``poses.camera_model``: pinhole, simple_radial, radial, opencv) is one
camera shared by all frames; COLMAP refines its coefficients in bundle adjustment unless the
input states them (``distortion`` in cameras.json, nerfstudio's ``k1..p2``, a COLMAP model's
camera), which are then held fixed. Frames with distortion are undistorted once here into
``frames_undistorted/`` (same K): every later stage sees a pinhole camera.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import torch

import dist_core as dc

from .. import lens
from ..console import native_output_to
from ..errors import InputError
from ..formats import (CAMERAS, UNDISTORTED, finite_array, read_cameras, read_frame_index, read_image, read_json,
                       write_cameras, write_image)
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
        return cf.K * scale, None, cf.distortion
    return cf.K * scale, {n: (cf.Ks[i] * scale, cf.R[i], cf.t[i]) for i, n in enumerate(cf.names)}, cf.distortion


def from_nerfstudio(path: Path, known: set[str], scale: float):
    """nerfstudio's camera-to-world in OpenGL axes (y up, z back) -> OpenCV world-to-camera,
    and its distortion ``k1, k2, k3, p1, p2`` (top level: one camera for all frames)."""
    doc = read_json(path)
    if str(doc.get("camera_model", "OPENCV")).upper() not in ("OPENCV", "PINHOLE"):
        raise InputError(path, f"camera_model {doc['camera_model']!r} is not supported (OPENCV or PINHOLE)")
    if any(f.get(k) not in (None, 0) for f in doc.get("frames", []) if isinstance(f, dict) for k in lens.ORDER):
        raise InputError(path, "per-frame distortion is not supported: give k1..p2 once, at the top level")
    if doc.get("k4") not in (None, 0):
        raise InputError(path, "k4 (fisheye) is not supported")
    dist = lens.coefficients({k: finite_array([doc.get(k, 0.0)], (1,), path, k)[0] for k in lens.ORDER})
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
    return by_stem, dist


def _model_poses(rec, names: list[str], scale: float, where: Path):
    """Poses by frame stem from a pycolmap Reconstruction and the distortion of its camera
    (one for all frames, as this pipeline models a video)."""
    by_name = {Path(n).stem: n for n in names}
    poses, dists = {}, []
    for img in rec.images.values():
        stem = Path(img.name).stem
        if stem not in by_name or not img.has_pose:
            continue
        cam = rec.cameras[img.camera_id]
        K, d = lens.from_colmap(cam.model.name, cam.params, where)
        dists.append(np.zeros(5) if d is None else d)
        T = img.cam_from_world().matrix()
        poses[stem] = (K * scale, np.asarray(T[:3, :3]), np.asarray(T[:3, 3]))
    if dists and np.ptp(np.stack(dists), axis=0).max() > 1e-9:
        raise InputError(where, "frames have different lens distortion: one camera per video is supported")
    return poses, (lens.coefficients(dict(zip(lens.ORDER, dists[0]))) if dists else None)


def run_colmap(cfg, workdir: Path, names: list[str], size: tuple[int, int], K_known, images: str = "frames",
               dist_known=None):
    """pycolmap SfM on the frames in ``workdir/images`` of ``size`` (W, H), with intrinsics
    ``K_known`` [4] at that size or a guess, and distortion ``dist_known`` [5] (held fixed)
    or ``cfg.poses.camera_model``'s refined from zero -> (poses by name, K at that size;
    distortion [5] or None; points [P, 3])."""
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
    model = "OPENCV" if dist_known is not None else lens.CAMERA_MODELS[cfg.poses.camera_model]
    params = lens.colmap_params(model, K, dist_known)
    reader = pycolmap.ImageReaderOptions(camera_model=model, camera_params=",".join(f"{v:.9g}" for v in params))
    db = col / "database.db"
    # A fixed seed and one thread for extraction, matching and mapping: the same frames give
    # the same poses on every run (with threads, the demo's camera centres moved by ~0.2 units
    # between two runs and its Chamfer x1000 went from 0.90 to 1.54).
    pycolmap.set_random_seed(int(cfg.seed))
    threads = int(cfg.poses.threads)
    opts = pycolmap.IncrementalPipelineOptions(ba_refine_focal_length=K_known is None, ba_refine_principal_point=False,
                                               ba_refine_extra_params=dist_known is None and model != "PINHOLE", random_seed=int(cfg.seed),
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
            k = min(int(cfg.poses.loop_closure), len(names) // 2)
            if k > 0:  # no vocabulary tree here (none can be downloaded): the loop's pairs by name
                files = sorted(p.name for p in (workdir / images).iterdir())
                pairs = col / "loop_pairs.txt"
                pairs.write_text("".join(f"{a} {b}\n" for a in files[:k] for b in files[-k:]))
                pycolmap.match_image_pairs(db, matching_options=matching, verification_options=verification,
                                           pairing_options=pycolmap.ImportedPairingOptions(match_list_path=pairs))
        models = pycolmap.incremental_mapping(db, workdir / images, col / "sparse", options=opts)
        if not models:
            raise InputError(workdir / "colmap", "COLMAP reconstructed no model (too little texture or overlap?)")
        rec = max(models.values(), key=lambda m: m.num_reg_images())
        ba = pycolmap.BundleAdjustmentOptions(refine_focal_length=opts.ba_refine_focal_length, refine_principal_point=False,
                                              refine_extra_params=opts.ba_refine_extra_params, print_summary=False)
        ba.ceres.solver_options.num_threads = threads
        misregistered = drop_misregistered(rec, ba)
    rec.write(str(col / "sparse"))
    pts = np.array([p.xyz for p in rec.points3D.values()], dtype=np.float64).reshape(-1, 3)
    poses, dist = _model_poses(rec, names, 1.0, col / "sparse")
    return poses, dist, pts, misregistered


# A frame whose mean reprojection error is several times the median frame's sits in a wrong
# pose that bundle adjustment cannot leave. Seen on pmo_ground cars: two frames at 5.1-5.9x the
# median (1.4-1.6 px), their centres 23% of the orbit's radius off (a flip of PnP on points
# mostly on the ground); they pulled every other camera 1-5% off. Well-registered frames of
# twelve such scenes were at most 2.0x. The floor keeps sub-pixel noise on near-perfect input
# from counting.
MISREGISTERED_RATIO = 3.0
MISREGISTERED_MIN_PX = 0.75


def reprojection_errors(rec) -> dict[int, float]:
    """Mean reprojection error in pixels of each registered image of a pycolmap
    Reconstruction, by image id."""
    out = {}
    for im in rec.images.values():
        if not im.has_pose:
            continue
        obs = [p for p in im.points2D if p.has_point3D()]
        if not obs:
            continue
        X = np.array([rec.points3D[p.point3D_id].xyz for p in obs])
        xy = rec.cameras[im.camera_id].img_from_cam(im.cam_from_world() * X)
        out[im.image_id] = float(np.linalg.norm(np.asarray(xy)[:, :2] - np.array([p.xy for p in obs]), axis=1).mean())
    return out


def drop_misregistered(rec, ba_options) -> list[dict]:
    """Deregisters the frames of ``rec`` (in place) whose mean reprojection error is above
    both ``MISREGISTERED_RATIO`` times the median frame's and ``MISREGISTERED_MIN_PX``, then
    bundle-adjusts the rest. Never drops a third of the frames or more (then the median itself
    is in doubt). -> ``[{"name", "error_px", "ratio"}]`` of those dropped."""
    import pycolmap

    err = reprojection_errors(rec)
    if len(err) < 3:
        return []
    med = float(np.median(list(err.values())))
    bad = [i for i, e in err.items() if e > max(MISREGISTERED_RATIO * med, MISREGISTERED_MIN_PX)]
    if not bad or 3 * len(bad) >= len(err):
        return []
    out = [{"name": Path(rec.images[i].name).stem, "error_px": round(err[i], 3), "ratio": round(err[i] / med, 2)}
           for i in sorted(bad, key=lambda i: rec.images[i].name)]
    for i in bad:
        rec.deregister_frame(rec.images[i].frame_id)
    pycolmap.bundle_adjustment(rec, ba_options)
    return out


def undistort_frames(workdir: Path, names: list[str], K: np.ndarray, dist: np.ndarray | None, index) -> None:
    """``frames/`` -> ``frames_undistorted/`` (same K [4] at the ingested size); none without
    distortion, and a stale folder from an earlier run removed. Undistorted from COLMAP's
    larger copy where ingest kept one, then downsized as ingest downsizes: resampled once at
    the fit's size the frames come out blurred (docs/reconstruction.md, "Lens distortion")."""
    out = workdir / UNDISTORTED
    if out.exists():
        shutil.rmtree(out)
    if dist is None or not (workdir / "frames").is_dir():
        return
    fix = lens.undistorter(K, dist, index.size)
    tmp = workdir / (UNDISTORTED + ".partial")  # readers switch folders only once it is whole
    tmp.mkdir(exist_ok=True)
    for n in names:
        img = fix(read_image(workdir / index.sfm_dir / f"{n}.png"), "image")
        if img.shape[:2] != (index.height, index.width):
            img = cv2.resize(img, index.size, interpolation=cv2.INTER_AREA)
        write_image(tmp / f"{n}.png", img)
    tmp.rename(out)


def _poses(cfg, workdir: Path, index, known: set[str]) -> dict:
    src, names, scale = Path(cfg.input), index.names, index.scale
    K_known, poses, pts, source, dist, misregistered = None, None, None, None, None, []
    if (src / CAMERAS).exists():
        K_known, poses, dist = from_cameras_json(src / CAMERAS, known, scale, index.source_size)
        source = "given" if poses else None
    if poses is None:
        model = next((d for d in (src / "sparse" / "0", src / "sparse") if (d / "images.bin").exists()
                      or (d / "images.txt").exists()), None)
        if model is not None:
            import pycolmap

            poses, dist = _model_poses(pycolmap.Reconstruction(str(model)), names, scale, model)
            source = "colmap_model"
        elif (src / "transforms.json").exists():
            (poses, dist), source = from_nerfstudio(src / "transforms.json", known, scale), "nerfstudio"
        elif not index.colour:
            raise InputError(src, "no colour frames for COLMAP (depth or masks alone): give the poses in cameras.json")
        else:  # on the larger frames ingest kept for features, if any; K scaled to and fro
            f = index.sfm_scale / scale if index.sfm_scale else 1.0
            poses, dist, pts, misregistered = run_colmap(cfg, workdir, names, index.sfm_size,
                                                         None if K_known is None else K_known * f, index.sfm_dir, dist)
            poses = {n: (K / f, R, t) for n, (K, R, t) in poses.items()}
            source = "colmap"
    used = [n for n in names if n in poses]
    dropped = [n for n in names if n not in poses]
    need = cfg.poses.min_frames if source == "colmap" else 1  # SfM needs several; known poses one
    if len(used) < need:
        where = workdir / "colmap" if source == "colmap" else src
        raise InputError(where, f"only {len(used)} of {len(names)} frames have poses ({source}); at least {need} needed")
    f64 = lambda k: torch.tensor(np.stack([poses[n][k] for n in used]), dtype=torch.float64)  # noqa: E731
    Ks = f64(0)
    if dist is not None and not torch.all(Ks == Ks[0]):
        raise InputError(src, "lens distortion with per-frame intrinsics is not supported: one camera per video")
    if index.colour:
        undistort_frames(workdir, names, Ks[0].numpy(), dist, index)
    write_cameras(workdir / CAMERAS, dc.Camera(Ks, f64(1), f64(2), (index.height, index.width)), used, source, dist)
    if pts is not None:
        np.save(workdir / "points3D.npy", pts)
    warn = [f"poses: {len(dropped)} of {len(names)} frames have no pose and are left out: "
            f"{', '.join(dropped[:8])}{' ...' if len(dropped) > 8 else ''}"] if dropped else []
    if misregistered:
        ratios = ", ".join(f"{m['ratio']}x" for m in misregistered)
        warn.append(f"poses: {len(misregistered)} of them registered badly (mean reprojection error {ratios} "
                    f"the median frame's) and were dropped: {', '.join(m['name'] for m in misregistered)}")
    return {"poses_source": source, "frames_used": len(used), "dropped": dropped,
            "points3D": 0 if pts is None else len(pts), "warnings": warn, "misregistered": misregistered,
            "distortion": None if dist is None else [round(float(v), 5) for v in dist]}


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
