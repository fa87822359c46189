"""The public dist_core surface: the names and calls the pipeline is written against."""
import numpy as np
import torch

import dist_core as dc


def test_public_surface(tmp_path):
    field = dc.analytic.Sphere(radius=0.5)
    for name in ("Box", "Torus", "Plate", "Union"):
        assert issubclass(getattr(dc.analytic, name), dc.Field)
    dec = dc.Decoder(dc.DecoderSpec.preset("tiny"))
    dec.save(tmp_path / "prior", codes=torch.zeros(2, dec.spec.code_size))
    dec = dc.Decoder.load(str(tmp_path / "prior"))
    code = torch.zeros(dec.spec.code_size, requires_grad=True)
    bound = dec.bind(code)
    assert bound(torch.zeros(5, 3)).shape == (5,)
    K = (60.0, 60.0, 32.0, 24.0)
    cams = dc.Camera.look_at([[0, 0, 2.5], [2.5, 0, 0]], [0, 0, 0], [0, 1, 0], K, size=(48, 64))
    cfg = dc.TracerConfig.preset("dist")
    for name in ("naive", "fast"):
        dc.TracerConfig.preset(name)
    out = dc.render(field, cams, cfg)
    assert isinstance(out, dc.RenderOutput)
    assert out.depth.shape == (2, 48, 64) and out.hit.shape == (2, 48, 64) and out.hit.dtype == torch.bool
    assert out.normal.shape == (2, 48, 64, 3) and out.min_abs_sdf.shape == (2, 48, 64)
    assert isinstance(out.stats.queries, int) and out.stats.steps > 0 and out.stats.seconds > 0
    out.depth[out.hit].sum().backward()
    assert field.radius.grad is not None
    verts, faces = dc.marching_cubes(field, resolution=32)
    assert verts.shape[1] == 3 and faces.shape[1] == 3
    assert dc.chamfer(verts, verts) == 0.0
    c = dc.chamfer(torch.zeros(1, 3), torch.tensor([[0.01, 0.0, 0.0]]))
    assert isinstance(c, float) and abs(c - 2e-4) < 1e-9  # float32 input


def test_every_exported_name_resolves():
    for name in dc.__all__:
        assert getattr(dc, name) is not None, name
    assert issubclass(dc.TracerConfig, dc.MarchConfig) and issubclass(dc.TracerConfig, dc.StepConfig)
    assert isinstance(dc.bf16_supported("cpu"), bool)
    counter = dc.QueryCounter(dc.analytic.Sphere(radius=0.5), chunk=4)
    assert counter(torch.zeros(10, 3)).shape == (10,) and counter.n == 10
    t_near, _, hit = dc.ray_sphere(torch.tensor([[0.0, 0.0, 2.0]]), torch.tensor([[0.0, 0.0, -1.0]]), 1.0)
    assert hit.tolist() == [True] and t_near.tolist() == [1.0]
    assert dc.rotation_y_to(np.array([0.0, 0.0, 1.0])).shape == (3, 3)
    assert dc.Camera.unit_sphere_views(16, (35.0, 95.0)).B == 2
