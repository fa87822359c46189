"""The one reader and the one writer of every file that crosses a stage boundary.

A VIDEO_DIR (what a user or ``dist-sim`` hands in) and a work dir (what the stages write)
share these formats; docs/conventions.md describes them for people. Readers check what they
read and raise :class:`~pipeline.errors.InputError` naming the file and the problem.

    frames        images/*.png|jpg (input), frames/<name>.png + frames.json (ingest)
    cameras.json  intrinsics and world-to-camera poses (input, poses; optim/cameras.json:
                  optimize's refined cameras, which export and evaluate then use)
    similarity    {"scale", "R", "t"}, canonical -> world (gt/sim3.json; "sim3" in init.json
                  and optim/result.json)
    masks, depth  PNG masks and depth files (input), observe/masks.npy, observe/depth.npy
    init.json     align's similarity and code; optim/result.json, optimize's fit
    report.json   evaluate's report; run.json, what the current run did per stage
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np
import torch

import dist_core as dc

from .errors import InputError

IMAGE_EXT = (".png", ".jpg", ".jpeg")
CAMERAS = "cameras.json"
REFINED_CAMERAS = "optim/cameras.json"


# -- JSON -------------------------------------------------------------------------------------

def read_json(path: Path) -> dict:
    """A JSON object; a missing or malformed file is an InputError naming it."""
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(path, "missing") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        where = f" ({e.msg} at line {e.lineno})" if isinstance(e, json.JSONDecodeError) else ""
        raise InputError(path, f"malformed JSON{where}") from None
    if not isinstance(doc, dict):
        raise InputError(path, "malformed JSON (not an object)")
    return doc


def write_json(path: Path, doc: dict) -> None:
    """Written whole or not at all: a kill mid-write leaves the previous file."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, path)


def finite_array(v, shape: tuple[int, ...], path, what: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=np.float64)
    except (ValueError, TypeError):
        a = None
    if a is None or a.shape != shape or not np.isfinite(a).all():
        raise InputError(path, f"{what} must be a finite {'x'.join(map(str, shape))} array")
    return a


# -- images and frames ------------------------------------------------------------------------

def read_image(path: Path) -> np.ndarray:
    """A colour image [H, W, 3] uint8, BGR (OpenCV's order)."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "unreadable image")
    return img


def to_uint8(image: np.ndarray) -> np.ndarray:
    """Float image in [0, 1] -> uint8, rounded."""
    return np.clip(np.rint(image * 255.0), 0, 255).astype(np.uint8)


def write_image(path: Path, image: np.ndarray) -> None:
    """``image``: [H, W, 3] uint8 BGR, or float RGB in [0, 1]; JPEG at quality 92."""
    import cv2

    if image.dtype != np.uint8:
        image = cv2.cvtColor(to_uint8(image), cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, 92] if Path(path).suffix.lower() in (".jpg", ".jpeg") else []
    cv2.imwrite(str(path), image, params)


def image_files(folder: Path) -> list[Path]:
    """The frame images of a folder, sorted by name."""
    return sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in IMAGE_EXT)


def scaled(size, scale: float) -> tuple[int, int]:
    """An image size (W, H) times ``scale``, rounded: how ingest resizes frames."""
    return round(size[0] * scale), round(size[1] * scale)


@dataclass
class FrameIndex:
    """``frames.json``: the frames ingest kept, at ``width`` x ``height`` (the input's
    ``source_size`` times ``scale``). ``input_names``: every input frame, kept or not (pose
    files may name any)."""

    width: int
    height: int
    source_size: list[int]  # [W, H]
    scale: float
    source_kind: str  # video | images | none (views of depth or masks alone: no frames/ images)
    frames: list[dict]  # {"name", "source", "index", "sharpness"} per kept frame
    rejected_blurry: list[str] = field(default_factory=list)
    input_names: list[str] = field(default_factory=list)
    sfm_scale: float | None = None  # frames_sfm/: the frames COLMAP sees at this input scale; None: frames/

    @property
    def names(self) -> list[str]:
        return [f["name"] for f in self.frames]

    @property
    def size(self) -> tuple[int, int]:  # (W, H), OpenCV's order
        return self.width, self.height

    @property
    def sfm_dir(self) -> str:
        """The folder of the frames COLMAP sees: their own larger copy, or the fit's."""
        return "frames_sfm" if self.sfm_scale else "frames"

    @property
    def sfm_size(self) -> tuple[int, int]:  # (W, H) of the frames in sfm_dir
        return scaled(self.source_size, self.sfm_scale) if self.sfm_scale else self.size

    @property
    def colour(self) -> bool:
        """Whether ``frames/`` holds images (not for an input of depth or masks alone)."""
        return self.source_kind != "none"


def write_frames(workdir: Path, index: FrameIndex,
                 images: Iterable[tuple[str, np.ndarray, np.ndarray | None]]) -> None:
    """For every (name, image, image for COLMAP or None) as it comes (BGR uint8):
    ``frames/<name>.png`` and ``frames_sfm/<name>.png``; then ``frames.json``."""
    out, sfm = Path(workdir) / "frames", Path(workdir) / "frames_sfm"
    for d in (out, sfm):
        d.mkdir(parents=True, exist_ok=True)
        for old in d.glob("*.png"):
            old.unlink()
    for name, img, big in images:
        write_image(out / f"{name}.png", img)
        if big is not None:
            write_image(sfm / f"{name}.png", big)
    if not any(sfm.iterdir()):
        sfm.rmdir()
    write_json(Path(workdir) / "frames.json", {
        "source_kind": index.source_kind, "width": index.width, "height": index.height,
        "source_size": list(index.source_size), "scale": index.scale, "frames": index.frames,
        "rejected_blurry": index.rejected_blurry, "input_names": index.input_names, "sfm_scale": index.sfm_scale})


def read_frame_index(workdir: Path) -> FrameIndex:
    path = Path(workdir) / "frames.json"
    d = read_json(path)
    try:
        return FrameIndex(int(d["width"]), int(d["height"]), list(d["source_size"]), float(d["scale"]),
                          d["source_kind"], list(d["frames"]), list(d.get("rejected_blurry", [])),
                          list(d.get("input_names", [f["name"] for f in d["frames"]])), d.get("sfm_scale"))
    except (KeyError, TypeError, ValueError):
        raise InputError(path, "not a frames.json written by ingest (rerun with force=[ingest])") from None


UNDISTORTED = "frames_undistorted"  # written by poses when the lens distorts


def read_frame(workdir: Path, name: str, rgb: bool = False) -> np.ndarray:
    """The ingested frame ``name`` [H, W, 3] uint8 (BGR, or RGB with ``rgb``), undistorted
    where poses found lens distortion."""
    folder = Path(workdir) / UNDISTORTED
    img = read_image((folder if folder.is_dir() else Path(workdir) / "frames") / f"{name}.png")
    return np.ascontiguousarray(img[..., ::-1]) if rgb else img


# -- cameras.json -----------------------------------------------------------------------------

@dataclass
class CameraFile:
    """``cameras.json``: the image size and shared ``K`` = (fx, fy, cx, cy), and, when poses
    are known, per frame its name, K [N, 4], world-to-camera R [N, 3, 3] and t [N, 3]
    (float64)."""

    width: int
    height: int
    K: np.ndarray  # [4]
    names: list[str]
    Ks: np.ndarray | None = None  # [N, 4]
    R: np.ndarray | None = None  # [N, 3, 3]
    t: np.ndarray | None = None  # [N, 3]
    source: str | None = None  # who made the poses: given, colmap, colmap_model, nerfstudio
    # Lens distortion of every frame, OpenCV's [k1, k2, p1, p2, k3]; None: pinhole. In the
    # work dir's cameras.json it says the frames were undistorted into ``frames_undistorted/``.
    distortion: np.ndarray | None = None

    @property
    def posed(self) -> bool:
        return bool(self.names)

    def camera(self, dtype: torch.dtype = torch.float64) -> dc.Camera:
        """The posed frames as one Camera batch [N]."""
        return dc.Camera(torch.tensor(self.Ks, dtype=torch.float64), torch.tensor(self.R, dtype=torch.float64),
                         torch.tensor(self.t, dtype=torch.float64), (self.height, self.width)).to(dtype=dtype)


def _rotation(v, path, what: str) -> np.ndarray:
    R = finite_array(v, (3, 3), path, what)
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise InputError(path, f"{what} is not a rotation (orthonormal with determinant +1)")
    return R


def _intrinsics(v, path, what: str) -> np.ndarray:
    K = finite_array(v, (4,), path, what)
    if K[0] <= 0 or K[1] <= 0:
        raise InputError(path, f"degenerate intrinsics {what} = {K.tolist()} (fx, fy must be positive)")
    return K


def read_cameras(path: Path, known: set[str] | None = None) -> CameraFile:
    """``cameras.json`` checked: positive size and focal lengths, rotations, and (with
    ``known``) frame names among the input frames. ``distortion``, when present, is OpenCV's
    [k1, k2, p1, p2] or [k1, k2, p1, p2, k3], shared by all frames."""
    doc = read_json(path)
    try:
        W, H = int(doc["width"]), int(doc["height"])
        K = _intrinsics(doc["K"], path, "K")
    except (KeyError, TypeError, ValueError):
        raise InputError(path, "needs 'width', 'height' and 'K' = [fx, fy, cx, cy]") from None
    if W <= 0 or H <= 0:
        raise InputError(path, f"width and height must be positive, got {W}x{H}")
    frames = doc.get("frames") or []
    if not isinstance(frames, list):
        raise InputError(path, "'frames' must be a list")
    dist = None
    if doc.get("distortion") is not None:
        n = len(doc["distortion"]) if isinstance(doc["distortion"], list) else 0
        if n not in (4, 5):
            raise InputError(path, "'distortion' must be OpenCV's [k1, k2, p1, p2] or [k1, k2, p1, p2, k3]")
        dist = np.zeros(5)
        dist[:n] = finite_array(doc["distortion"], (n,), path, "distortion")
        dist = dist if np.any(dist != 0) else None
    names, Ks, Rs, ts = [], [], [], []
    for f in frames:
        if not isinstance(f, dict) or "name" not in f or "R" not in f or "t" not in f:
            raise InputError(path, "each frame needs 'name', 'R' (3x3) and 't' (3)")
        name = str(f["name"])
        if known is not None and name not in known:
            raise InputError(path, f"names frame {name!r}, which is not among the input frames")
        if name in names:
            raise InputError(path, f"names frame {name!r} twice")
        names.append(name)
        Ks.append(_intrinsics(f.get("K", K), path, f"K of frame {name}"))
        Rs.append(_rotation(f["R"], path, f"R of frame {name}"))
        ts.append(finite_array(f["t"], (3,), path, f"t of frame {name}"))
    if not names:
        return CameraFile(W, H, K, [], source=doc.get("source"), distortion=dist)
    return CameraFile(W, H, K, names, np.stack(Ks), np.stack(Rs), np.stack(ts), doc.get("source"), dist)


def write_cameras(path: Path, cams: dc.Camera, names: list[str] | None, source: str | None = None,
                  distortion: np.ndarray | None = None) -> None:
    """``cams`` [N] as cameras.json; ``names=None`` writes the intrinsics only (poses
    unknown). A frame carries its own K only where it differs from the first's;
    ``distortion`` [5] (OpenCV's order) is written when given."""
    H, W = cams.size
    K = cams.K.detach().double()
    shared = bool(torch.all(K == K[0]))
    doc = {"width": W, "height": H, "K": K[0].tolist()}
    if source is not None:
        doc["source"] = source
    if distortion is not None:
        doc["distortion"] = [float(v) for v in distortion]
    if names is not None:
        R, t = cams.R.detach().double(), cams.t.detach().double()
        doc["frames"] = [{"name": n, "R": R[i].tolist(), "t": t[i].tolist(), **({} if shared else {"K": K[i].tolist()})}
                         for i, n in enumerate(names)]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_json(path, doc)


def stage_cameras(workdir: Path, refined: bool = False, dtype: torch.dtype = torch.float64) -> tuple[dc.Camera, list[str]]:
    """The work dir's cameras [N] and frame names: the poses stage's or, with ``refined``,
    optimize's refined ones where it wrote them (``optim.refine_cameras``)."""
    path = Path(workdir) / REFINED_CAMERAS
    if not (refined and path.exists()):
        path = Path(workdir) / CAMERAS
    cf = read_cameras(path)
    if not cf.posed:
        raise InputError(path, "has no poses (rerun with force=[poses])")
    return cf.camera(dtype), cf.names


# -- the similarity ---------------------------------------------------------------------------

@dataclass
class Similarity:
    """Canonical -> world, ``x_w = scale * R @ x_c + t``; JSON ``{"scale", "R", "t"}``."""

    scale: float
    R: np.ndarray  # [3, 3]
    t: np.ndarray  # [3]

    @classmethod
    def parse(cls, d, path) -> "Similarity":
        if not isinstance(d, dict) or not {"scale", "R", "t"} <= set(d):
            raise InputError(path, "a similarity needs 'scale', 'R' (3x3) and 't' (3)")
        s = finite_array(d["scale"], (), path, "scale")
        if s <= 0:
            raise InputError(path, f"similarity scale must be positive, got {float(s)}")
        return cls(float(s), _rotation(d["R"], path, "similarity R"), finite_array(d["t"], (3,), path, "similarity t"))

    @classmethod
    def of(cls, sim: dc.Sim3) -> "Similarity":
        return cls(float(sim.scale), sim.R.detach().cpu().numpy(), sim.trans.detach().cpu().numpy())

    def sim3(self) -> dc.Sim3:
        return dc.Sim3.from_matrix(self.scale, torch.tensor(self.R), torch.tensor(self.t))

    def to_dict(self) -> dict:
        return {"scale": float(self.scale), "R": np.asarray(self.R).tolist(), "t": np.asarray(self.t).tolist()}


def read_similarity(path: Path) -> Similarity:
    """A file holding one similarity (``gt/sim3.json``)."""
    return Similarity.parse(read_json(path), path)


def write_similarity(path: Path, sim: Similarity) -> None:
    write_json(path, sim.to_dict())


# -- masks and depth --------------------------------------------------------------------------

def read_mask(path: Path) -> np.ndarray:
    """A mask image -> bool [H, W]: nonzero = object (any channel) in a lossless file; in a
    JPEG, above half the range, since its compression turns black background near the object
    grey (thresholding those at > 0 grew the demo's masks by 11%)."""
    import cv2

    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise InputError(path, "unreadable mask image")
    m = m.max(-1) if m.ndim == 3 else m
    return m > (np.iinfo(m.dtype).max // 2 if Path(path).suffix.lower() in (".jpg", ".jpeg") else 0)


def write_mask(path: Path, mask: np.ndarray) -> None:
    """bool [H, W] -> PNG, 255 = object."""
    import cv2

    cv2.imwrite(str(path), mask.astype(np.uint8) * 255)


def read_depth(path: Path) -> np.ndarray:
    """A depth file -> z-depth in metres [H, W] float32, 0 = missing. ``.npy``: float metres
    (0 or NaN missing); otherwise a single-channel 16-bit PNG in millimetres."""
    import cv2

    path = Path(path)
    if path.suffix == ".npy":
        try:
            d = np.load(path)
        except (ValueError, OSError):
            raise InputError(path, "not a readable .npy array") from None
        if not np.issubdtype(d.dtype, np.floating):
            raise InputError(path, f"depth .npy must be float metres, got {d.dtype}")
        d = d.astype(np.float32)
        if d.ndim != 2:
            raise InputError(path, f"depth must be a 2-D array, got shape {d.shape}")
    else:
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise InputError(path, "unreadable depth image")
        if raw.dtype != np.uint16 or raw.ndim != 2:
            raise InputError(path, f"depth PNG must be single-channel 16-bit millimetres, got {raw.dtype} "
                                   f"with {1 if raw.ndim == 2 else raw.shape[2]} channels")
        d = raw.astype(np.float32) / 1000.0
    if np.isnan(d).all():
        raise InputError(path, "depth is NaN everywhere")
    if np.isinf(d).any():
        raise InputError(path, "depth has infinite values (mark missing depth with 0 or NaN)")
    if (np.nan_to_num(d) < 0).any():
        raise InputError(path, f"negative depth (min {np.nanmin(d):.3f})")
    return np.nan_to_num(d, nan=0.0)


def write_depth(path: Path, depth: np.ndarray) -> None:
    """``.png``: uint16 millimetres (0 = missing, beyond 65.535 m clipped); ``.npy``: metres."""
    if Path(path).suffix == ".npy":
        np.save(path, depth.astype(np.float32))
        return
    import cv2

    cv2.imwrite(str(path), np.clip(np.rint(depth.astype(np.float64) * 1000.0), 0, 65535).astype(np.uint16))


def write_observations(workdir: Path, masks: np.ndarray | None, depth: np.ndarray | None,
                       unsure: np.ndarray | None = None) -> None:
    """``observe/masks.npy`` bool [N, H, W], ``observe/depth.npy`` float32 metres [N, H, W]
    and ``observe/unsure.npy`` bool [N, H, W] (pixels whose mask label is not to be trusted:
    estimated masks), frames in cameras.json order; what is None is removed."""
    out = Path(workdir) / "observe"
    out.mkdir(parents=True, exist_ok=True)
    for name, a in (("masks.npy", masks), ("depth.npy", depth), ("unsure.npy", unsure)):
        if a is None:
            (out / name).unlink(missing_ok=True)
        else:
            np.save(out / name, a)


def read_observations(workdir: Path) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(masks [N, H, W] bool or None, depth [N, H, W] float32 metres or None)."""
    out = Path(workdir) / "observe"
    got = []
    for name in ("masks.npy", "depth.npy"):
        p = out / name
        try:
            got.append(np.load(p) if p.exists() else None)
        except (ValueError, OSError, EOFError):
            raise InputError(p, "damaged (rerun with force=[observe])") from None
    return got[0], got[1]


def read_unsure(workdir: Path) -> np.ndarray | None:
    """``observe/unsure.npy`` bool [N, H, W], or None where every mask label is trusted."""
    p = Path(workdir) / "observe" / "unsure.npy"
    try:
        return np.load(p) if p.exists() else None
    except (ValueError, OSError, EOFError):
        raise InputError(p, "damaged (rerun with force=[observe])") from None


# -- align's start, optimize's fit ------------------------------------------------------------

@dataclass
class Fit:
    """A shape code [L] and a similarity: align's start (``init.json``) or optimize's result
    (``optim/result.json``); ``doc`` holds the file's other fields."""

    code: torch.Tensor
    sim: Similarity
    doc: dict


def _read_fit(path: Path) -> Fit:
    doc = read_json(path)
    if not isinstance(doc.get("code"), list) or "sim3" not in doc:
        raise InputError(path, "needs 'code' (a list) and 'sim3'")
    code = torch.tensor(finite_array(doc["code"], (len(doc["code"]),), path, "code").tolist(), dtype=torch.float32)
    return Fit(code, Similarity.parse(doc["sim3"], path), doc)


def _write_fit(path: Path, code: torch.Tensor, sim: Similarity, extra: dict) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_json(path, {"code": code.detach().cpu().tolist(), "sim3": sim.to_dict(), **extra})


def read_given_start(path: Path) -> tuple[Similarity, torch.Tensor | None]:
    """A user's start: a similarity file (like ``gt/sim3.json``), or an init.json with
    ``sim3`` and, optionally, ``code``."""
    doc = read_json(path)
    if "sim3" not in doc:
        return Similarity.parse(doc, path), None
    if "code" not in doc:
        return Similarity.parse(doc["sim3"], path), None
    fit = _read_fit(path)
    return fit.sim, fit.code


def read_init(workdir: Path) -> Fit:
    return _read_fit(Path(workdir) / "init.json")


def write_init(workdir: Path, code: torch.Tensor, sim: Similarity, **extra) -> None:
    _write_fit(Path(workdir) / "init.json", code, sim, extra)


def read_result(workdir: Path) -> Fit:
    return _read_fit(Path(workdir) / "optim" / "result.json")


def write_result(workdir: Path, code: torch.Tensor, sim: Similarity, **extra) -> None:
    _write_fit(Path(workdir) / "optim" / "result.json", code, sim, extra)


# -- meshes -----------------------------------------------------------------------------------

def write_mesh(path: Path, verts: np.ndarray, faces: np.ndarray, colours: np.ndarray | None = None) -> None:
    """A triangle mesh (verts [V, 3], faces [F, 3]) as PLY, with RGB uint8 vertex colours
    [V, 3] when given."""
    import trimesh

    rgba = None if colours is None else np.concatenate([colours, np.full((len(colours), 1), 255, np.uint8)], 1)
    trimesh.Trimesh(vertices=np.asarray(verts, np.float64), faces=np.asarray(faces, np.int64), vertex_colors=rgba,
                    process=False).export(str(path))


def read_mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(verts [V, 3] float64, faces [F, 3] int64) of a mesh file."""
    import trimesh

    try:
        m = trimesh.load(str(path), force="mesh")
    except (OSError, ValueError) as e:
        raise InputError(path, f"unreadable mesh ({e})") from None
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64).reshape(-1, 3)


# -- the fit's log ----------------------------------------------------------------------------

def write_fit_log(workdir: Path, rows: list[dict]) -> None:
    """``optim/log.csv``: one row a step (columns: every key any row has; ``val_iou`` only on
    validated steps)."""
    import csv

    with open(Path(workdir) / "optim" / "log.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
        w.writeheader()
        w.writerows(rows)


def read_fit_log(workdir: Path) -> list[dict]:
    """The rows of ``optim/log.csv`` as strings ([] without one)."""
    import csv

    path = Path(workdir) / "optim" / "log.csv"
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# -- reports ----------------------------------------------------------------------------------

def read_report(workdir: Path) -> dict:
    return read_json(Path(workdir) / "report.json")


def write_report(workdir: Path, report: dict, markdown: str) -> None:
    write_json(Path(workdir) / "report.json", report)
    (Path(workdir) / "report.md").write_text(markdown)


def read_run_log(workdir: Path) -> dict:
    """``run.json``: per stage of the current run, its seconds and whether it ran."""
    p = Path(workdir) / "run.json"
    return read_json(p) if p.exists() else {}


def write_run_log(workdir: Path, log: dict) -> None:
    write_json(Path(workdir) / "run.json", log)
