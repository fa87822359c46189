"""The reconstruction config (``dist-recon``) as typed dataclasses, and Hydra composition.

``ReconConfig`` is registered in Hydra's ConfigStore as ``recon_schema``; ``configs/recon.yaml``
builds on it, so a misspelt key (``optim.itres=5``) or a wrong type fails before any stage
runs, naming the key. The ``prior`` group is the training schema (``pipeline.priors.config``):
a reconstruction reads only its ``name``.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from typing import Optional

import torch

import dist_core as dc
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig

from . import CONFIG_DIR
from .errors import InputError
from .priors.config import PriorConfig
from .segment import SegmentConfig


@dataclass
class TracerSection:
    """Which sphere tracer a stage renders with: a dist_core preset (naive, parallel,
    dynamic, aggressive, dist, dist100, fast, reference) and the gradient scheme where
    gradients are taken (dist: DIST's practical one; implicit: the exact surface-point one)."""

    preset: str = "fast"
    gradient: str = "implicit"
    interior_samples: int = 32  # samples along a false hit's ray for its deepest f (silhouette loss)
    # Empty-space skipping for scattered rays (dist_core.occupancy): cells per axis of the
    # bounding sphere's occupancy grid, built each step; 0: off. The demo's optimize stage
    # 64.0 -> 60.2 s at the same Chamfer (docs/performance.md, "Empty-space skipping").
    skip_cells: int = 24

    def build(self) -> dc.TracerConfig:
        return dc.TracerConfig.preset(self.preset, gradient=self.gradient, interior_samples=self.interior_samples,
                                      skip_cells=self.skip_cells)


@dataclass
class IngestConfig:
    stride: int = 1  # keep the sharpest frame of every window of this many
    max_frames: int = 40  # thinned evenly to at most this many
    max_side: int = 320  # longer image side after resizing (the fit's images)
    sfm_max_side: int = 1600  # longer side of the frames COLMAP's features see (never upscaled); 0: the input's
    blur_reject: bool = True
    blur_ratio: float = 0.3  # drop frames whose sharpness is below this fraction of the median


@dataclass
class PosesConfig:
    min_frames: int = 5  # frames COLMAP must register (given poses: one is enough)
    exhaustive_max: int = 40  # exhaustive matching up to this many frames, sequential above
    overlap: int = 10  # sequential matching window
    # Sequential matching also matches the first this many frames with the last this many:
    # an orbit ends where it began, and without the pairs the loop stays open (0: off).
    loop_closure: int = 5
    focal_prior: float = 1.2  # focal = this * longer side when no intrinsics are given
    threads: int = 1  # COLMAP threads (extraction, matching, mapping); 1 with the seed: repeatable poses
    # The lens COLMAP fits, one for all frames: pinhole | simple_radial (k1) | radial (k1, k2)
    # | opencv (k1, k2, p1, p2). Phones: simple_radial. Distortion the input states is used as is.
    camera_model: str = "pinhole"


@dataclass
class ObserveConfig:
    # auto: the input's masks/, else estimated from the posed colour frames (pipeline/segment.py),
    # else none; given: masks/ when there are any; estimate: always estimated; none: no masks.
    masks: str = "auto"
    segment: SegmentConfig = field(default_factory=SegmentConfig)  # the estimate's settings
    depth_keep: str = "dense"  # dense | "<p>%" | <points per frame>


@dataclass
class AlignConfig:
    source: str = "search"  # search: visual hull, up and heading; given: the similarity in init_file
    init_file: str = "init.json"  # given: in the input folder; {"scale", "R", "t"} or {"sim3": ..., "code": ...}
    headings: int = 16  # 22.5 degree steps, then
    refine_rounds: int = 3  # halvings of the step around the best (2.8 degrees)
    views: int = 8
    image_side: int = 64
    hull_resolution: int = 64
    # Carve with each mask dilated by a voxel's projected half-diagonal, so that a voxel the
    # mask only partly covers is kept: parts thinner than a voxel (a tall table's legs) then
    # stay in the hull that places the start. Off by default until the tables are rerun with it.
    hull_dilate: bool = False
    resolution: int = 96  # marching cubes of the mean shape scoring the headings (IoU within 0.004 of a traced one)


@dataclass
class OptimConfig:
    iters: int = 200  # with 1,024 rays a view: the demo 0.648 against 0.841 (2,048 x 150) in 0.8x the time
    views_per_step: int = 4
    # Pixels of the full frames per view and step; 0: whole images at image_side. With the
    # unbiased weights steps buy more than rays: docs/reconstruction.md, "Fewer rays once
    # they are weighted".
    rays_per_view: int = 1024
    boundary_frac: float = 0.5  # of those, drawn from a band around the mask outline
    depth_frac: float = 0.25  # and from the pixels with depth (all of them when fewer: sparse depth)
    # The silhouette loss weighs each ray by 1 / (its pixel's chance of being drawn): the mean
    # over the whole frame, as with uniform rays, however many the band takes.
    unbiased: bool = True
    image_side: int = 64  # whole-image mode, the final IoU and the previews
    lr_code: float = 0.01
    lr_sim: float = 0.003  # chair 10000, true cameras: 0.001 left 0.016 of translation error (z), 0.003 0.005
    lr_final: float = 0.1  # cosine decay of both rates to this fraction at the last step
    code_warmup: int = 0  # steps over which the code's rate ramps up from 0 (docs/reconstruction.md)
    w_sil: float = 1.0
    w_miss: float = 1.0  # weight of missed mask pixels against false hits in the silhouette loss
    w_depth: float = 1.0
    # DIST's photometric warp to the nearest view (colour L1); 0: off. None: AUTO_PHOTO (0.03
    # beside given masks, 0.1 beside estimated ones, 0.03 again where those agree with their
    # hull, AGREEING_HULL) where the frames are colour, the fit sees masks and no depth, and
    # there are two views or more (pipeline/stages/optimize.py, photo_weight), else off.
    w_photo: float | None = None
    w_code: float = 0.01
    refine_cameras: bool = False  # per-camera pose updates (COLMAP's noise); optim/cameras.json
    lr_cam: float = 1.0e-4
    w_cam: float = 1.0
    tracer: TracerSection = field(default_factory=TracerSection)
    freeze_code: bool = False  # keep the start code (align.source=given with a code in init_file)
    freeze_sim: bool = False  # keep the start similarity (the placement known)
    start_candidates: int = 0  # >0: start from the best of the mean code and this many training codes
    # >1 (with start_candidates): the best this many of those, and the mean code, are each
    # fitted start_trial_steps steps on the same rays; the lowest loss over the last half wins
    start_trials: int = 0
    start_trial_steps: int = 10
    restarts: int = 0
    restart_iters: int = 10
    restart_sigma: float = 0.05
    ckpt_every: int = 10
    keep_best: bool = True  # fall back to the best validated state when the last one's IoU on
    keep_best_margin: float = 0.02  # val_views is lower by more than this
    val_views: int = 8
    val_every: int = 30  # steps between those validations (8 whole views: ~1.3 steps' time each)
    preview_every: int = 50


@dataclass
class DeepSDFConfig:
    """``method=deepsdf``: DeepSDF's code fit to the back-projected depth (Park et al. 2019):
    each depth point at SDF 0, one ``eta`` in front of it along the viewing ray at +eta and
    one behind at -eta (canonical units; ours: a quarter of the training clamp of 0.1)."""

    eta: float = 0.025
    iters: int = 800  # Adam steps, the rate x0.1 at half
    lr: float = 5e-3
    samples_per_iter: int = 8000  # half from the points in front and on, half behind
    code_init_std: float = 0.01
    code_reg: float = 1e-4
    bf16: str = "auto"  # bf16 autocast where the CPU multiplies bf16 natively (on, off)


@dataclass
class LinConfig:
    """``method=lin``: the Lin et al.-style photometric mesh optimisation
    (pipeline/stages/lin.py); iterations, views a step, rays a view, the similarity's rate,
    the schedule and the seed are ``optim``'s, so both methods run on one budget."""

    variant: str = "code"  # code: the prior's mesh moved by its code (MeshSDF); vertices: free vertices
    resolution: int = 48  # marching cubes grid of the prior's mesh (a few thousand vertices)
    # Adam's rate for the code (optim.lr_code is DIST's). Chair 10000 (pmo, true cameras, 150
    # steps, Chamfer x1000 from 5.37 at the start): 0.01 -> 15.7, 0.003 -> 7.0, 0.001 -> 0.90;
    # each step's photometric gradient is noisy and Adam takes a full step along it.
    lr_code: float = 1.0e-3
    w_photo: float = 1.0  # colour L1 between a frame and its partner through the halfway view
    w_mask: float = 0.0  # silhouette term (lin_mask); Lin use no masks
    w_scale: float = 0.01  # Lin's -log(scale / its start): keeps the mesh from shrinking
    w_lap: float = 1.0  # vertices: uniform Laplacian^2 / mean edge^2
    w_edge: float = 1.0  # vertices: relative change of the edge lengths^2
    lr_vert: float = 1.0e-3  # vertices: Adam's rate for the offsets (canonical units)
    occlusion_tol: float = 1.0e-3  # relative: a ray meeting a surface this close past the point still sees it


@dataclass
class ExportConfig:
    resolution: int = 128  # marching cubes grid over the canonical cube
    overlays: int = 6  # frames with the fit's silhouette drawn on them
    colour_views: int = 12  # frames the vertex colours are taken from; 0: no colours


@dataclass
class EvaluateConfig:
    n_points: int = 30000
    pictures: bool = True  # report/ (curves, mesh views); off in the tables (2 s a run)


@dataclass
class ReconConfig:
    prior: PriorConfig = field(default_factory=PriorConfig)
    input: str = MISSING  # the VIDEO_DIR (given positionally)
    workdir: str = MISSING  # configs/recon.yaml: outputs/<input folder name>
    prior_dir: Optional[str] = None  # a prior folder in DeepSDF's layout; overrides prior=<name>
    seed: int = 0
    # dist: DIST's differentiable sphere tracing (optim); deepsdf: DeepSDF's code fit to the
    # back-projected depth points (the sparse-depth baseline; needs depth and given cameras);
    # lin: a Lin et al.-style photometric mesh optimisation (the video baseline; ``lin``).
    method: str = "dist"
    # torch threads. null (the default): what a launcher leaves this job (joblib's workers get
    # OMP_NUM_THREADS = cores / jobs), else every core this process may use: 2 made the demo's
    # optimize 1.41x faster on an idle 2-core machine. Beside other busy jobs set 1: spinning
    # intra-op threads lose the cores they wait for (a run at 2 beside other jobs had not
    # finished after 35 min; 1 thread: 192 s), which is why the tables and the tests run at 1.
    # The thread count changes the sums' rounding: resume a run with the count it started with.
    threads: Optional[int] = None
    # Where the tensors live: auto (CUDA when torch sees one, else the CPU), cpu, cuda, cuda:<n>.
    device: str = "auto"
    force: list[str] = field(default_factory=list)  # stages to rerun even when done, e.g. [optimize,export]
    only: Optional[str] = None  # run this one stage (its inputs must exist), e.g. export
    ingest: IngestConfig = field(default_factory=IngestConfig)
    poses: PosesConfig = field(default_factory=PosesConfig)
    observe: ObserveConfig = field(default_factory=ObserveConfig)
    align: AlignConfig = field(default_factory=AlignConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    deepsdf: DeepSDFConfig = field(default_factory=DeepSDFConfig)
    lin: LinConfig = field(default_factory=LinConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    evaluate: EvaluateConfig = field(default_factory=EvaluateConfig)

    def torch_threads(self) -> int:
        """``threads``, or what a launcher leaves this job (joblib's workers get
        OMP_NUM_THREADS = cores / jobs), or every core this process may use."""
        if self.threads:
            return int(self.threads)
        omp = os.environ.get("OMP_NUM_THREADS", "")
        return int(omp) if omp.isdigit() and int(omp) > 0 else len(os.sched_getaffinity(0))

    def check(self) -> None:
        """Values the types allow but nothing can run with: an InputError naming the key."""
        torch_device(self)
        if self.threads is not None and self.threads < 1:
            raise InputError("threads", f"must be at least 1 (or null: every core), got {self.threads}")
        for key, lo in (("ingest.stride", 1), ("ingest.max_frames", 0), ("ingest.max_side", 0), ("ingest.sfm_max_side", 0),
                        ("poses.min_frames", 1), ("align.headings", 1), ("align.views", 1), ("align.image_side", 8),
                        ("align.resolution", 8),
                        ("optim.iters", 0), ("optim.views_per_step", 1), ("optim.rays_per_view", 0),
                        ("optim.image_side", 8), ("optim.ckpt_every", 1), ("optim.val_views", 1), ("optim.val_every", 1),
                        ("optim.preview_every", 1), ("optim.start_candidates", 0), ("optim.start_trials", 0),
                        ("optim.start_trial_steps", 1),
                        ("deepsdf.iters", 1), ("deepsdf.samples_per_iter", 2), ("lin.resolution", 8),
                        ("export.resolution", 8),
                        ("export.overlays", 0), ("export.colour_views", 0),
                        ("evaluate.n_points", 1)):
            section, name = key.split(".")
            if getattr(getattr(self, section), name) < lo:
                raise InputError(key, f"must be at least {lo}, got {getattr(getattr(self, section), name)}")
        for key in ("optim.tracer",):
            t = getattr(getattr(self, key.split(".")[0]), "tracer")
            try:
                t.build()
            except ValueError as e:
                raise InputError(key, str(e)) from None
            if t.gradient not in ("dist", "implicit"):
                raise InputError(f"{key}.gradient", f"must be dist or implicit, got {t.gradient!r}")
        if not (0 <= self.optim.boundary_frac and 0 <= self.optim.depth_frac
                and self.optim.boundary_frac + self.optim.depth_frac <= 1):
            raise InputError("optim.depth_frac", "optim.boundary_frac and optim.depth_frac are shares of the rays: "
                                                 "each at least 0, together at most 1")
        for key, value, allowed in (("method", self.method, ("dist", "deepsdf", "lin")),
                                    ("lin.variant", self.lin.variant, ("code", "vertices")),
                                    ("poses.camera_model", self.poses.camera_model,
                                     ("pinhole", "simple_radial", "radial", "opencv")),
                                    ("observe.masks", self.observe.masks, ("auto", "given", "estimate", "none")),
                                    ("deepsdf.bf16", str(self.deepsdf.bf16).lower(), ("auto", "on", "off"))):
            if value not in allowed:
                raise InputError(key, f"must be {' or '.join(allowed)}, got {value!r}")
        if self.align.source not in ("search", "given"):
            raise InputError("align.source", f"must be search or given, got {self.align.source!r}")
        keep = str(self.observe.depth_keep)
        if not (keep == "dense" or re.fullmatch(r"\d+(\.\d+)?%", keep) and 0 < float(keep[:-1]) <= 100
                or keep.isdigit() and int(keep) > 0):
            raise InputError("observe.depth_keep", f"must be dense, a share such as 10% or a point count, got {keep!r}")

    @property
    def prior_ref(self) -> str:
        """The prior this run uses: ``prior_dir`` if set, else ``prior.name``."""
        return str(self.prior_dir) if self.prior_dir else str(self.prior.name)


ConfigStore.instance().store(name="recon_schema", node=ReconConfig)


def torch_device(cfg) -> torch.device:
    """``cfg.device`` as a torch device (``auto``: the first CUDA device when there is one);
    an InputError naming ``device`` for a value that is not one or a GPU that is not there."""
    name = str(cfg.device)
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if not re.fullmatch(r"cpu|cuda(:\d+)?", name):
        raise InputError("device", f"must be auto, cpu, cuda or cuda:<n>, got {name!r}")
    dev = torch.device(name)
    if dev.type == "cuda" and not (torch.cuda.is_available() and (dev.index or 0) < torch.cuda.device_count()):
        raise InputError("device", f"{name} asked for, but torch sees {torch.cuda.device_count()} CUDA devices "
                                   f"(device=auto uses one where there is one)")
    return dev


def compose(config_name: str, overrides: list[str] | None = None) -> DictConfig:
    """The config a Hydra app of ours (``recon``, ``train``, ``sim``) builds from these
    overrides, outside the app (tests, scripts, experiments)."""
    from hydra import compose as hydra_compose, initialize_config_dir

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        return hydra_compose(config_name=config_name, overrides=list(overrides or []))
