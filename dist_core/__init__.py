"""dist_core: DeepSDF priors, cameras, DIST's differentiable sphere tracer, losses, meshing.

Pure torch: no file IO beyond checkpoints, no configs, no printing.

    import dist_core as dc
    field = dc.analytic.Sphere(radius=0.5)
    cams = dc.Camera.look_at(eye, target, up, K, size=(H, W))
    out = dc.render(field, cams, dc.TracerConfig.preset("dist"))
"""
from . import analytic, camera, decoder, field, losses, meshing, meshops, metrics, occupancy, precision, rays, renderer, tracer
from .camera import Camera, Sim3, SimilarityField, rotation_y_to, so3_exp, so3_log
from .decoder import Decoder, DecoderSpec
from .field import Field, QueryCounter
from .meshing import export_mesh, marching_cubes, sample_surface
from .metrics import chamfer, chamfer_meshes, chamfer_parts, iou
from .precision import bf16_supported
from .rays import ray_sphere
from .renderer import RenderOutput, StepConfig, TracerConfig, render
from .tracer import MarchConfig, trace

__all__ = [
    "Camera", "Decoder", "DecoderSpec", "Field", "MarchConfig", "QueryCounter", "RenderOutput", "Sim3",
    "SimilarityField", "StepConfig", "TracerConfig", "bf16_supported", "chamfer", "chamfer_meshes", "chamfer_parts",
    "export_mesh", "iou", "marching_cubes", "ray_sphere", "render", "rotation_y_to", "sample_surface",
    "so3_exp", "so3_log", "trace",
    "analytic", "camera", "decoder", "field", "losses", "meshing", "meshops", "metrics", "occupancy", "precision", "rays",
    "renderer", "tracer",
]
