"""The dist_core calls DESIGN.md lists as a contract, exactly as written there."""
import torch

import dist_core as dc


def test_design_md_public_surface(tmp_path):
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
