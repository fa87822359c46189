"""The prior training schema (``dist-train``; the ``prior`` group of every config).

``TrainApp`` is registered in Hydra's ConfigStore as ``train_schema``; ``configs/train.yaml``
and ``configs/prior/*.yaml`` build on it, and ``configs/recon.yaml`` uses the same ``prior``
group (a reconstruction reads its ``name``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig

import dist_core as dc

from .. import REPO_ROOT
from .samples import SamplingConfig


@dataclass
class MeshFolderConfig:
    folder: str = MISSING  # .obj/.ply/.off/.stl files; a relative path is read from the repository root
    rotate_y_deg: float = 0.0  # turns the folder's front to +z
    long_axis_x: bool = False  # turn meshes whose z extent exceeds x by 90 degrees (tables)
    validation: list[str] = field(default_factory=list)  # file stems held out of training
    repeat: int = 1  # times each of its training meshes (and each copy) is drawn per epoch
    # Augmented copies of each training mesh, each a training shape with its own code:
    mirror: bool = False  # the mesh mirrored about x = 0 (the left-right plane of chairs and tables)
    stretch: list[list[float]] = field(default_factory=list)  # per copy [sx, sy, sz] scale factors


@dataclass
class SourceConfig:
    category: str = MISSING
    procedural: bool = True  # procedural shapes of `category` join the training set
    train_seeds: list[int] = field(default_factory=lambda: [0, 200])  # [start, stop)
    test_seeds: list[int] = field(default_factory=lambda: [10000, 10020])  # held out
    meshes: list[MeshFolderConfig] = field(default_factory=list)


@dataclass
class DecoderConfig:
    code_size: int = 64
    dims: list[int] = field(default_factory=lambda: [192] * 6)
    latent_in: list[int] = field(default_factory=lambda: [3])
    dropout_prob: float = 0.0  # DeepSDF: 0.2 on every hidden layer; 0 disables dropout
    weight_norm: bool = True

    def spec(self) -> dc.DecoderSpec:
        n = len(self.dims)
        return dc.DecoderSpec(
            code_size=self.code_size, dims=tuple(self.dims),
            dropout=tuple(range(n)) if self.dropout_prob > 0 else None,
            dropout_prob=self.dropout_prob, norm_layers=tuple(range(n)),
            latent_in=tuple(self.latent_in), weight_norm=self.weight_norm)


@dataclass
class SamplesConfig:
    n: int = 30000  # per shape; DeepSDF uses 500,000
    uniform_frac: float = 0.06
    seed: int = 0
    surface_resolution: int = 128

    def sampling(self) -> SamplingConfig:
        return SamplingConfig(self.n, self.uniform_frac, self.seed, self.surface_resolution)


@dataclass
class TrainingConfig:
    epochs: int = 500
    scenes_per_batch: int = 16
    samples_per_scene: int = 2048
    lr_decoder: float = 5e-4
    lr_codes: float = 1e-3
    lr_halve_every: int = 125  # DeepSDF: 500 of 2001 epochs
    clamp: float = 0.1
    code_reg: float = 1e-4
    code_reg_ramp: int = 25  # epochs; DeepSDF: 100 of 2001
    code_init_std: float = 1.0  # x 1 / sqrt(code_size)
    code_max_norm: float = 1.0
    checkpoint_every: int = 25
    keep_snapshots: int = 2  # numbered snapshots kept besides latest
    bf16: str = "auto"  # auto (where the CPU has AVX512-BF16/AMX), on, off
    seed: int = 0
    threads: Optional[int] = None  # torch threads; null: torch's default
    max_minutes: Optional[float] = None  # stop after this much training (checkpointed)
    # Warm start: a trained prior of the same architecture (a dist-train output) whose decoder
    # weights start this run, and whose codes start the training shapes it shares by name
    # (the others start as usual). A relative path is read from the repository root.
    init_from: Optional[str] = None


@dataclass
class EvalConfig:
    n_test: int = 20  # held-out procedural shapes (from source.test_seeds)
    n_train: int = 20  # training shapes reconstructed from their learned codes
    iters: int = 800  # DeepSDF's reconstruction: 800 Adam steps, lr x0.1 at half
    lr: float = 5e-3
    samples_per_iter: int = 8000
    bf16: str = "auto"  # the fit's decoder passes in bf16 autocast (auto: where fast)
    fp32_iters: int = 80  # ... except the last ones, which refine the code in float32
    code_init_std: float = 0.01
    code_reg: float = 1e-4
    samples: int = 100000  # dense SDF samples of each evaluated shape
    resolution: int = 128  # marching cubes of reconstructions and procedural ground truth
    chamfer_points: int = 30000
    grid: int = 8  # shapes in the PNG grid


@dataclass
class PriorConfig:
    name: str = MISSING
    source: SourceConfig = field(default_factory=SourceConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    samples: SamplesConfig = field(default_factory=SamplesConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


@dataclass
class TrainApp:
    prior: PriorConfig = field(default_factory=PriorConfig)
    out: str = MISSING
    cache: str = "~/.cache/dist-recon/sdf_samples"  # sample files, shared by runs with the same settings
    resume: bool = True
    device: str = "auto"  # auto (CUDA when torch sees one), cpu, cuda, cuda:<n>


ConfigStore.instance().store(name="train_schema", node=TrainApp)


def compose(overrides: list[str] | None = None) -> DictConfig:
    """The training config as ``dist-train`` would build it (for tests and scripts)."""
    from ..config import compose as compose_app  # pipeline.config imports this module's schema

    return compose_app("train", overrides)


def mesh_folder(folder: str) -> Path:
    """A config's mesh folder: absolute as given, relative from the repository root."""
    p = Path(folder).expanduser()
    return p if p.is_absolute() else REPO_ROOT / p
