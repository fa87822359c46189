"""Typed configs of the simulator; the YAML presets in ``configs/`` are merged over these.

``SimConfig`` is registered in Hydra's ConfigStore as ``sim_schema`` (``configs/sim.yaml``
builds on it), so misspelt keys and wrong types fail before anything renders. Effect
options live in the effects' own modules (``scene.params.<effect>``), trajectory options in
``trajectories`` (one dataclass per kind, checked when the run starts).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .effects import EffectParams
from .errors import SimConfigError


CAMERA_MODES = ("given", "intrinsics", "hidden")


@dataclass
class ShapeConfig:
    mesh: Optional[str] = None  # a mesh file (.obj/.ply/.off/...): wins over the others
    analytic: Optional[str] = None  # a fixed analytic shape (shapes.ANALYTIC), e.g. armchair
    category: str = "chair"  # procedural category; for a mesh file, the category recorded
    seed: int = 0
    resolution: int = 128  # marching-cubes grid of analytic / procedural shapes


@dataclass
class IntrinsicsConfig:
    width: int = 320
    height: int = 240
    fx: float = 300.0
    fy: Optional[float] = None  # null: fx
    cx: Optional[float] = None  # null: width / 2
    cy: Optional[float] = None  # null: height / 2

    def K(self) -> list[float]:
        fy = self.fx if self.fy is None else self.fy
        cx = self.width / 2 if self.cx is None else self.cx
        cy = self.height / 2 if self.cy is None else self.cy
        return [float(self.fx), float(fy), float(cx), float(cy)]


@dataclass
class PlacementConfig:
    """Canonical -> world similarity: scale, then rotation about y, then translation."""

    scale: float = 1.0
    yaw_deg: float = 0.0
    translation: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    # Lift the shape so its lowest point rests at y = translation[1] (on a table top).
    on_ground: bool = False


@dataclass
class LightConfig:
    """One directional light (world frame, pointing from the surface to the light)."""

    direction: list[float] = field(default_factory=lambda: [0.4, 1.0, 0.6])
    ambient: float = 0.35
    diffuse: float = 0.65


@dataclass
class SceneConfig:
    name: str = "scene"
    seed: int = 0  # every random effect draws from its own stream of this seed
    cameras: str = "given"  # given | intrinsics | hidden (see pipeline.sim docstring)
    intrinsics: IntrinsicsConfig = field(default_factory=IntrinsicsConfig)
    trajectory: Any = field(default_factory=lambda: {"kind": "orbit"})
    placement: PlacementConfig = field(default_factory=PlacementConfig)
    light: LightConfig = field(default_factory=LightConfig)
    image_format: str = "png"  # png | jpg, for images/
    effects: list[str] = field(default_factory=list)  # run in this order, nothing else runs
    params: EffectParams = field(default_factory=EffectParams)  # options of every effect


@dataclass
class SimConfig:
    out: str = MISSING
    shape: ShapeConfig = field(default_factory=ShapeConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)


ConfigStore.instance().store(name="sim_schema", node=SimConfig)


def typed(schema, cfg, where: str):
    """Merge ``cfg`` over the dataclass ``schema``; config mistakes become SimConfigError."""
    try:
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), cfg))
    except OmegaConfBaseException as e:
        msg = str(e).splitlines()[0]
        raise SimConfigError(f"{where}: {msg}") from None


def sim_config(cfg: DictConfig | dict) -> SimConfig:
    cfg = OmegaConf.create(cfg)
    if "out" not in cfg or OmegaConf.is_missing(cfg, "out"):
        raise SimConfigError("out=<dir> is required: the VIDEO_DIR to write")
    sim = typed(SimConfig, cfg, "config")
    if sim.scene.cameras not in CAMERA_MODES:
        raise SimConfigError(f"scene.cameras must be one of {CAMERA_MODES}, got {sim.scene.cameras!r}")
    if sim.scene.image_format not in ("png", "jpg"):
        raise SimConfigError(f"scene.image_format must be png or jpg, got {sim.scene.image_format!r}")
    return sim


def compose(overrides: list[str] = ()) -> DictConfig:
    """The config ``dist-sim`` would run with these overrides (for tests and scripts)."""
    from ..config import compose as compose_app

    return compose_app("sim", list(overrides))
