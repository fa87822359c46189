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
from .io import cameras_json, clear_outputs, write_frames, write_gt, write_json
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
    return f"interim-procedural:{sim.shape.category}"


def run(cfg, reporter: Reporter = Silent()) -> dict:
    """Simulate the scene of ``cfg`` (``configs/sim.yaml`` composed) into ``cfg.out``."""
    start = perf_counter()
    sim = sim_config(cfg)
    scene = sim.scene
    steps = plan(scene)  # config mistakes surface before any work
    trajectory = trajectories.trajectory_config(scene.trajectory)
    timings = {}

    with reporter.step("building the shape"):
        t = perf_counter()
        verts, faces, category, seed = shape_mesh(sim.shape)
        timings["shape"] = perf_counter() - t
    mesh = place(verts, faces, scene.placement)
    cams = trajectories.cameras(trajectory, mesh.centre, scene.intrinsics, effect_rng(scene.seed, "trajectory"))
    names = [f"{i:06d}" for i in range(cams.B)]

    out = Path(sim.out)
    out.mkdir(parents=True, exist_ok=True)
    clear_outputs(out)

    t = perf_counter()
    caster = RayCaster(mesh)
    timings["raycast_build"] = perf_counter() - t
    t = perf_counter()
    frames = [Frame(names[i], caster.cast(cams[i])) for i in reporter.track(range(cams.B), "ray casting", cams.B)]
    timings["raycast"] = perf_counter() - t
    timings["raycast_fps"] = cams.B / max(timings["raycast"], 1e-9)

    seq = Sequence(scene, mesh, caster, cams, frames, out,
                   written_cameras=cams if scene.cameras == "given" else None)
    ran = {}
    for name, options in steps:
        with reporter.step(f"effect {name}"):
            t = perf_counter()
            REGISTRY[name].apply(seq, options, effect_rng(scene.seed, name))
            ran[name] = {"seconds": perf_counter() - t, **seq.notes.get(name, {})}

    t = perf_counter()
    counts = write_frames(seq, scene.image_format)
    if scene.cameras != "hidden":
        write_json(out / "cameras.json",
                   cameras_json(seq.written_cameras or cams, names if scene.cameras == "given" else None))
    write_gt(out, mesh, cams, names)
    timings["write"] = perf_counter() - t
    timings["total"] = perf_counter() - start

    meta = {
        "scene": scene.name,
        "category": category or sim.shape.category,
        "seed": seed,
        "scene_seed": scene.seed,
        "shape": {"source": _shape_source(sim), "vertices": len(verts), "faces": len(faces)},
        "frames": cams.B,
        "width": cams.size[1],
        "height": cams.size[0],
        "cameras": scene.cameras,
        "outputs": {**counts, **({"video": seq.video.name} if seq.video else {})},
        "depth": {"format": seq.depth_format, "units": "mm" if seq.depth_format == "png" else "m"}
        if "depth" in counts else None,
        "effects": ran,
        "timings": timings,
        "config": {"shape": OmegaConf.to_container(OmegaConf.structured(sim.shape)),
                   "scene": OmegaConf.to_container(OmegaConf.structured(scene))},
    }
    write_json(out / "meta.json", meta)
    return meta
