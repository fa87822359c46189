"""One simulator run: shape -> placement -> cameras -> ray casts -> listed effects -> files.

``run(cfg, reporter) -> meta`` is what ``dist-sim`` calls and what tests call directly.
"""
from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path
from time import perf_counter
from typing import Iterable, Protocol

from omegaconf import OmegaConf

from . import trajectories
from .config import SimConfig, sim_config
from .effects import REGISTRY, effect_rng, plan
from ..formats import CAMERAS, write_cameras, write_json
from .io import clear_outputs, write_frames, write_gt
from .raycast import RayCaster, place
from .shapes import shape_mesh
from .state import Frame, Sequence


class Reporter(Protocol):
    """Progress for people; the CLI's is rich, the default says nothing."""

    def track(self, items: Iterable, description: str, total: int) -> Iterable: ...

    def step(self, description: str): ...  # a context manager around one long step


class Silent:
    def track(self, items, description, total):
        return items

    def step(self, description):
        return nullcontext()


def _shape_source(sim: SimConfig) -> str:
    if sim.shape.mesh:
        return f"mesh:{sim.shape.mesh}"
    if sim.shape.analytic:
        return f"analytic:{sim.shape.analytic}"
    return f"procedural:{sim.shape.category}"


def _sequence(sim: SimConfig, trajectory, reporter: Reporter, timings: dict) -> tuple[Sequence, dict]:
    """Shape, placement, true cameras and the ray cast of every view; facts for meta.json."""
    scene = sim.scene
    with reporter.step("building the shape"):
        t = perf_counter()
        verts, faces, category, seed = shape_mesh(sim.shape)
        timings["shape"] = perf_counter() - t
    mesh = place(verts, faces, scene.placement)
    cams = trajectories.cameras(trajectory, mesh.centre, scene.intrinsics, effect_rng(scene.seed, "trajectory"))

    out = Path(sim.out)
    out.mkdir(parents=True, exist_ok=True)
    clear_outputs(out)

    t = perf_counter()
    caster = RayCaster(mesh)
    timings["raycast_build"] = perf_counter() - t
    t = perf_counter()
    frames = [Frame(f"{i:06d}", caster.cast(cams[i])) for i in reporter.track(range(cams.B), "ray casting", cams.B)]
    timings["raycast"] = perf_counter() - t
    timings["raycast_fps"] = cams.B / max(timings["raycast"], 1e-9)

    seq = Sequence(scene, mesh, caster, cams, frames, out,
                   written_cameras=cams if scene.cameras == "given" else None)
    shape = {"category": category or sim.shape.category, "seed": seed, "source": _shape_source(sim),
             "vertices": len(verts), "faces": len(faces)}
    return seq, shape


def _apply_effects(seq: Sequence, steps, reporter: Reporter) -> dict:
    """Only the listed effects, in order; their seconds and notes for meta.json."""
    ran = {}
    for name, options in steps:
        with reporter.step(f"effect {name}"):
            t = perf_counter()
            REGISTRY[name].apply(seq, options, effect_rng(seq.scene.seed, name))
            ran[name] = {"seconds": perf_counter() - t, **seq.notes.get(name, {})}
    return ran


def _write(seq: Sequence) -> dict:
    """Frames, cameras.json (as scene.cameras says) and gt/; the count written per folder."""
    counts = write_frames(seq, seq.scene.image_format)
    names = [f.name for f in seq.frames]
    mode = seq.scene.cameras
    if mode != "hidden":
        cams = seq.written_cameras if mode == "given" else seq.cameras
        write_cameras(seq.out / CAMERAS, cams, names if mode == "given" else None,
                      distortion=seq.distortion if seq.distortion_stated else None)
    write_gt(seq.out, seq.mesh, seq.cameras, names, seq.distortion)
    if seq.video is not None:
        counts["video"] = seq.video.name
    return counts


def run(cfg, reporter: Reporter = Silent()) -> dict:
    """Simulate the scene of ``cfg`` (``configs/sim.yaml`` composed) into ``cfg.out``;
    returns what it wrote to meta.json."""
    start = perf_counter()
    sim = sim_config(cfg)
    steps = plan(sim.scene)  # config mistakes surface before any work
    trajectory = trajectories.trajectory_config(sim.scene.trajectory)
    timings = {}
    seq, shape = _sequence(sim, trajectory, reporter, timings)
    ran = _apply_effects(seq, steps, reporter)
    t = perf_counter()
    written = _write(seq)
    timings["write"] = perf_counter() - t
    timings["total"] = perf_counter() - start
    H, W = seq.size
    meta = {
        "scene": sim.scene.name,
        "category": shape.pop("category"),
        "seed": shape.pop("seed"),
        "scene_seed": sim.scene.seed,
        "shape": shape,
        "frames": len(seq.frames),
        "width": W,
        "height": H,
        "cameras": sim.scene.cameras,
        "outputs": written,
        "depth": {"format": seq.depth_format, "units": "mm" if seq.depth_format == "png" else "m"}
        if "depth" in written else None,
        "effects": ran,
        "timings": timings,
        "config": {"shape": OmegaConf.to_container(OmegaConf.structured(sim.shape)),
                   "scene": {**OmegaConf.to_container(OmegaConf.structured(sim.scene)),
                             "trajectory": OmegaConf.to_container(OmegaConf.structured(trajectory))}},
    }
    write_json(seq.out / "meta.json", meta)
    return meta
