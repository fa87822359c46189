"""dist_core: DeepSDF priors, cameras, DIST's differentiable sphere tracer, losses, meshing.

Pure torch: no file IO beyond checkpoints, no configs, no printing. Submodules load on first
use (PEP 562) so ``import dist_core`` stays cheap.

    import dist_core as dc
    field = dc.analytic.Sphere(radius=0.5)
    cams = dc.Camera.look_at(eye, target, up, K, size=(H, W))
    out = dc.render(field, cams, dc.TracerConfig.preset("dist"))
"""
import importlib

_ATTRS = {
    "Field": "field",
    "Camera": "camera",
    "Sim3": "camera",
    "so3_exp": "camera",
    "so3_log": "camera",
    "SimilarityField": "camera",
    "TracerConfig": "tracer",
    "trace": "tracer",
    "render": "renderer",
    "RenderOutput": "renderer",
    "Decoder": "decoder",
    "DecoderSpec": "decoder",
    "marching_cubes": "meshing",
    "sample_surface": "meshing",
    "export_mesh": "meshing",
    "chamfer": "metrics",
    "chamfer_meshes": "metrics",
    "iou": "metrics",
}
_MODULES = {"analytic", "camera", "decoder", "field", "losses", "meshing", "metrics", "renderer", "tracer"}

__all__ = sorted(set(_ATTRS) | _MODULES)


def __getattr__(name):
    if name in _MODULES:
        return importlib.import_module(f".{name}", __name__)
    if name in _ATTRS:
        return getattr(importlib.import_module(f".{_ATTRS[name]}", __name__), name)
    raise AttributeError(f"module 'dist_core' has no attribute {name!r}")
