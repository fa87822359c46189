"""DeepSDF decoder: architecture, official checkpoint compatibility, folded binding, marching.

The truth for checkpoints is ``OfficialDecoder`` below: a copy of the official
``deep_sdf/networks/deep_sdf_decoder.py`` (old-style ``nn.utils.weight_norm``), not our code.
"""
from __future__ import annotations

import json
import warnings

import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

from dist_core.decoder import (
    CheckpointError,
    Decoder,
    DecoderField,
    DecoderSpec,
    MarchingDecoderField,
)
from dist_core.field import Field
from dist_core.precision import bf16_supported


class OfficialDecoder(nn.Module):
    """Copy of the official DeepSDF decoder (Park et al. 2019), trimmed of comments."""

    def __init__(self, latent_size, dims, dropout=None, dropout_prob=0.0, norm_layers=(),
                 latent_in=(), weight_norm=False, xyz_in_all=None, use_tanh=False,
                 latent_dropout=False):
        super().__init__()
        dims = [latent_size + 3] + dims + [1]
        self.num_layers = len(dims)
        self.norm_layers = norm_layers
        self.latent_in = latent_in
        self.latent_dropout = latent_dropout
        self.xyz_in_all = xyz_in_all
        self.weight_norm = weight_norm
        for layer in range(0, self.num_layers - 1):
            if layer + 1 in latent_in:
                out_dim = dims[layer + 1] - dims[0]
            else:
                out_dim = dims[layer + 1]
                if self.xyz_in_all and layer != self.num_layers - 2:
                    out_dim -= 3
            if weight_norm and layer in self.norm_layers:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", FutureWarning)  # deprecated API, on purpose
                    lin = nn.utils.weight_norm(nn.Linear(dims[layer], out_dim))
            else:
                lin = nn.Linear(dims[layer], out_dim)
            setattr(self, "lin" + str(layer), lin)
            if (not weight_norm) and self.norm_layers is not None and layer in self.norm_layers:
                setattr(self, "bn" + str(layer), nn.LayerNorm(out_dim))
        self.use_tanh = use_tanh
        if use_tanh:
            self.tanh = nn.Tanh()
        self.relu = nn.ReLU()
        self.dropout_prob = dropout_prob
        self.dropout = dropout
        self.th = nn.Tanh()

    def forward(self, input):
        xyz = input[:, -3:]
        if input.shape[1] > 3 and self.latent_dropout:
            latent_vecs = F.dropout(input[:, :-3], p=0.2, training=self.training)
            x = torch.cat([latent_vecs, xyz], 1)
        else:
            x = input
        for layer in range(0, self.num_layers - 1):
            lin = getattr(self, "lin" + str(layer))
            if layer in self.latent_in:
                x = torch.cat([x, input], 1)
            elif layer != 0 and self.xyz_in_all:
                x = torch.cat([x, xyz], 1)
            x = lin(x)
            if layer == self.num_layers - 2 and self.use_tanh:
                x = self.tanh(x)
            if layer < self.num_layers - 2:
                if (self.norm_layers is not None and layer in self.norm_layers
                        and not self.weight_norm):
                    x = getattr(self, "bn" + str(layer))(x)
                x = self.relu(x)
                if self.dropout is not None and layer in self.dropout:
                    x = F.dropout(x, p=self.dropout_prob, training=self.training)
        if hasattr(self, "th"):
            x = self.th(x)
        return x


# Small architectures: the paper layout, and one exercising LayerNorm + xyz_in_all + use_tanh.
SMALL_NET = {"dims": [48] * 6, "dropout": list(range(6)), "dropout_prob": 0.2,
             "norm_layers": list(range(6)), "latent_in": [3], "xyz_in_all": False,
             "use_tanh": False, "latent_dropout": False, "weight_norm": True}
LN_XYZ_NET = {"dims": [40] * 5, "dropout": [0, 1, 2], "dropout_prob": 0.1,
              "norm_layers": [0, 1, 2, 3, 4], "latent_in": [2], "xyz_in_all": True,
              "use_tanh": True, "latent_dropout": True, "weight_norm": False}
NETS = {"wn": (16, SMALL_NET), "ln_xyz": (12, LN_XYZ_NET)}


def _randomize_(module: nn.Module, seed: int) -> nn.Module:
    """Perturb every parameter so g != ||v||, LayerNorm is not identity, biases are not tiny."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.mul_(1 + 0.5 * torch.rand(p.shape, generator=g)).add_(
                0.05 * torch.randn(p.shape, generator=g))
    return module


def _realistic_(dec: Decoder, seed: int, out_std: float = 0.3) -> Decoder:
    """He-scaled random weights (activations keep their scale through depth, unlike torch's
    default init which makes the net almost constant) and a last layer scaled so the pre-tanh
    output over random codes and unit-cube points has std ``out_std``; one shape's sdf then
    spans about +-0.1..0.3 over the cube, the range of a DeepSDF trained with clamp 0.1."""
    g = torch.Generator().manual_seed(seed)
    n = dec.spec.num_linear
    with torch.no_grad():
        for l in range(n):
            lin = dec.linear(l)
            out_dim, fan_in = lin.weight.shape
            W = torch.randn(out_dim, fan_in, generator=g) * (2 / fan_in) ** 0.5
            if hasattr(lin, "parametrizations"):
                lin.parametrizations.weight.original1.copy_(W * 3.0)  # v's scale is arbitrary
                lin.parametrizations.weight.original0.copy_(W.norm(dim=1, keepdim=True))
            else:
                lin.weight.copy_(W)
            lin.bias.copy_(0.1 * torch.randn(out_dim, generator=g))
        L = dec.code_size
        x = torch.cat([0.3 * torch.randn(2000, L, generator=g),
                       torch.rand(2000, 3, generator=g) * 2 - 1], 1)
        was = dec.training
        pre = torch.atanh(dec.eval()(x).clamp(-0.999, 0.999))
        dec.train(was)
        last = dec.linear(n - 1)
        scale = out_std / pre.std()
        last.weight.mul_(scale)  # the last layer is never weight-normed in these specs
        last.bias.sub_(pre.mean()).mul_(scale)
    return dec


def _official(name: str, seed: int = 0) -> tuple[dict, OfficialDecoder]:
    L, net = NETS[name]
    torch.manual_seed(seed)
    ref = _randomize_(OfficialDecoder(L, **{**net, "dims": list(net["dims"])}), seed)
    specs = {"Description": "test", "NetworkArch": "deep_sdf_decoder", "CodeLength": L,
             "NetworkSpecs": net, "ClampingDistance": 0.1, "NumEpochs": 2001}
    return specs, ref.eval()


def _write_official(tmp_path, specs, ref, codes, epoch=17, legacy_codes=True, tag="latest"):
    (tmp_path / "ModelParameters").mkdir(parents=True, exist_ok=True)
    (tmp_path / "LatentCodes").mkdir(exist_ok=True)
    (tmp_path / "specs.json").write_text(json.dumps(specs))
    state = {"module." + k: v for k, v in ref.state_dict().items()}  # DataParallel names
    assert any(k.endswith(".weight_g") for k in state) == specs["NetworkSpecs"]["weight_norm"]
    torch.save({"epoch": epoch, "model_state_dict": state},
               tmp_path / "ModelParameters" / f"{tag}.pth")
    lat = codes.unsqueeze(1) if legacy_codes else {"weight": codes}  # [N, 1, L] in old files
    torch.save({"epoch": epoch, "latent_codes": lat}, tmp_path / "LatentCodes" / f"{tag}.pth")


def _inputs(L: int, n: int = 300, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.cat([0.3 * torch.randn(n, L, generator=g),
                      torch.rand(n, 3, generator=g) * 2 - 1], 1)  # [P, L+3]


def test_paper_config_parameter_count():
    dec = Decoder(DecoderSpec.preset("deepsdf"))
    assert sum(p.numel() for p in dec.parameters()) == 1_843_195
    # and the official module with the same specs agrees
    s = DecoderSpec.preset("deepsdf").to_specs()["NetworkSpecs"]
    ref = OfficialDecoder(256, **s)
    assert sum(p.numel() for p in ref.parameters()) == 1_843_195


def test_spec_json_roundtrip_and_official_defaults():
    for name in ("deepsdf", "small", "tiny"):
        spec = DecoderSpec.preset(name)
        assert DecoderSpec.from_specs(json.loads(json.dumps(spec.to_specs()))) == spec
    # Missing NetworkSpecs keys mean the official constructor defaults, not the paper's.
    spec = DecoderSpec.from_specs({"CodeLength": 8, "NetworkSpecs": {"dims": [16, 16]}})
    assert (spec.weight_norm, spec.norm_layers, spec.latent_in, spec.dropout,
            spec.dropout_prob, spec.xyz_in_all) == (False, (), (), None, 0.0, False)
    with pytest.raises(ValueError, match="unknown NetworkSpecs"):
        DecoderSpec.from_specs({"CodeLength": 8, "NetworkSpecs": {"dims": [16], "bogus": 1}})


@pytest.mark.parametrize("name", sorted(NETS))
@pytest.mark.parametrize("legacy_codes", [True, False])
def test_load_official_checkpoint(tmp_path, name, legacy_codes):
    specs, ref = _official(name)
    L = specs["CodeLength"]
    codes = torch.randn(5, L)
    _write_official(tmp_path, specs, ref, codes, legacy_codes=legacy_codes)

    dec = Decoder.load(tmp_path).eval()
    x = _inputs(L)
    with torch.no_grad():
        torch.testing.assert_close(dec(x), ref(x), rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(dec.codes, codes, rtol=0, atol=0)
    assert dec.epoch == 17
    # training-mode semantics match too (same dropout masks under the same seed)
    dec.train(), ref.train()
    torch.manual_seed(3)
    a = dec(x)
    torch.manual_seed(3)
    torch.testing.assert_close(a, ref(x), rtol=1e-6, atol=1e-7)


def test_load_numbered_epoch(tmp_path):
    specs, ref = _official("wn")
    _write_official(tmp_path, specs, ref, torch.randn(2, 16), epoch=500, tag="500")
    dec = Decoder.load(tmp_path, epoch=500)
    assert dec.epoch == 500 and dec.codes.shape == (2, 16)


@pytest.mark.parametrize("name", sorted(NETS))
def test_save_load_roundtrip_and_official_can_read_ours(tmp_path, name):
    specs, _ = _official(name)
    dec = _randomize_(Decoder(DecoderSpec.from_specs(specs)), 5).eval()
    codes = torch.randn(3, specs["CodeLength"])
    (tmp_path / "specs.json").write_text(json.dumps({"ClampingDistance": 0.1}))
    dec.save(tmp_path, codes=codes, epoch=9)

    back = Decoder.load(tmp_path).eval()
    x = _inputs(specs["CodeLength"])
    with torch.no_grad():
        torch.testing.assert_close(back(x), dec(x), rtol=0, atol=0)
    torch.testing.assert_close(back.codes, codes, rtol=0, atol=0)
    assert back.epoch == 9 and back.spec == dec.spec
    saved = json.loads((tmp_path / "specs.json").read_text())
    assert saved["ClampingDistance"] == 0.1 and saved["NetworkArch"] == "deep_sdf_decoder"

    # The official module (behind DataParallel naming) loads our file strictly.
    ref = OfficialDecoder(specs["CodeLength"], **specs["NetworkSpecs"]).eval()
    sd = torch.load(tmp_path / "ModelParameters" / "latest.pth")["model_state_dict"]
    ref.load_state_dict({k.removeprefix("module."): v for k, v in sd.items()}, strict=True)
    with torch.no_grad():
        torch.testing.assert_close(ref(x), dec(x), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("prefix", ["", "module."])
def test_new_style_parametrization_keys_load(tmp_path, prefix):
    specs, _ = _official("wn")
    dec = _randomize_(Decoder(DecoderSpec.from_specs(specs)), 6).eval()
    sd = dec.state_dict()
    assert any(".parametrizations.weight.original1" in k for k in sd)
    (tmp_path / "ModelParameters").mkdir()
    (tmp_path / "specs.json").write_text(json.dumps(specs))
    torch.save({"epoch": 1, "model_state_dict": {prefix + k: v for k, v in sd.items()}},
               tmp_path / "ModelParameters" / "latest.pth")
    back = Decoder.load(tmp_path).eval()
    assert back.codes is None
    x = _inputs(16)
    with torch.no_grad():
        torch.testing.assert_close(back(x), dec(x), rtol=0, atol=0)


def test_bad_checkpoint_names_the_file(tmp_path):
    specs, ref = _official("wn")
    _write_official(tmp_path, specs, ref, torch.randn(2, 16))
    f = tmp_path / "ModelParameters" / "latest.pth"
    data = torch.load(f)
    del data["model_state_dict"]["module.lin2.weight_g"]
    torch.save(data, f)
    with pytest.raises(CheckpointError, match=r"latest\.pth.*Missing key.*lin2") as e:
        Decoder.load(tmp_path)
    assert str(f) in str(e.value)

    # wrong code length in the latent codes file
    _write_official(tmp_path, specs, ref, torch.randn(2, 15))
    with pytest.raises(CheckpointError, match="CodeLength 16") as e:
        Decoder.load(tmp_path)
    assert str(tmp_path / "LatentCodes" / "latest.pth") in str(e.value)


@pytest.mark.parametrize("name", sorted(NETS))
def test_folded_bind_equals_unfolded_forward_values_and_grads(name):
    specs, _ = _official(name)
    L = specs["CodeLength"]
    dec = _randomize_(Decoder(DecoderSpec.from_specs(specs)), 7).double()
    dec.train()  # bind must still be dropout-free; the reference call below uses eval()
    xyz = _inputs(L, n=257)[:, -3:].double()
    code0 = 0.3 * torch.randn(L, dtype=torch.float64)

    code_a = code0.clone().requires_grad_()
    field = dec.bind(code_a, chunk_size=100)  # several chunks, ragged last one
    assert isinstance(field, Field) and isinstance(field, DecoderField)
    sdf = field(xyz)
    assert sdf.shape == (257,)
    w = torch.randn(257, dtype=torch.float64)
    ga = torch.autograd.grad((sdf * w).sum(), [code_a, *dec.parameters()])
    assert dec.training  # bind did not flip the mode

    code_b = code0.clone().requires_grad_()
    dec.eval()
    ref = dec(torch.cat([code_b.expand(257, L), xyz], 1)).squeeze(1)
    gb = torch.autograd.grad((ref * w).sum(), [code_b, *dec.parameters()])
    torch.testing.assert_close(sdf, ref, rtol=1e-12, atol=1e-13)
    for a, b in zip(ga, gb):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_bind_gradients_match_finite_differences():
    dec = _randomize_(Decoder(DecoderSpec.preset("tiny")), 8).double()
    code = (0.3 * torch.randn(8, dtype=torch.float64)).requires_grad_()
    pts = (torch.rand(20, 3, dtype=torch.float64) * 2 - 1).requires_grad_()
    # Fresh bind per call: the field holds the code by reference, gradcheck perturbs copies.
    assert torch.autograd.gradcheck(lambda c, p: dec.bind(c)(p), (code, pts), eps=1e-6,
                                    atol=1e-7)


def test_bind_sees_in_place_code_updates():
    dec = _randomize_(Decoder(DecoderSpec.preset("tiny")), 9).eval()
    code = torch.zeros(8, requires_grad=True)
    field = dec.bind(code)
    pts = torch.rand(50, 3) * 2 - 1
    before = field(pts).detach()
    opt = torch.optim.SGD([code], lr=0.5)
    field(pts).sum().backward()
    assert code.grad.abs().sum() > 0
    opt.step()
    after = field(pts).detach()
    ref = dec(torch.cat([code.detach().expand(50, 8), pts], 1)).squeeze(1).detach()
    torch.testing.assert_close(after, ref, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(before, after)


@pytest.mark.parametrize("name", sorted(NETS))
def test_for_marching_float32_matches_bind(name):
    specs, _ = _official(name)
    L = specs["CodeLength"]
    dec = _randomize_(Decoder(DecoderSpec.from_specs(specs)), 10)
    code = (0.3 * torch.randn(L)).requires_grad_()
    field = dec.bind(code, chunk_size=64)
    march = field.for_marching(torch.float32)
    assert isinstance(march, MarchingDecoderField)
    pts = torch.rand(200, 3) * 2 - 1
    out = march(pts)  # even outside no_grad, it builds no graph
    assert not out.requires_grad and out.dtype == torch.float32
    torch.testing.assert_close(out, field(pts).detach(), rtol=0, atol=1e-6)
    # a snapshot: later code updates are not seen
    with torch.no_grad():
        code.add_(1.0)
    torch.testing.assert_close(march(pts), out, rtol=0, atol=0)


# Max |bf16 march - fp32| over the unit cube. Measured over 5 seeds (20k points) on these
# He-scaled random nets: paper-size 1.2e-2..1.4e-2, small 1.0e-2..1.2e-2, LayerNorm+xyz_in_all
# 1.5e-2..3.5e-2 (mean abs ~2-3e-3 for all). Most of the mean error is bf16 rounding of the
# weights themselves (a smooth offset), so it cannot be bought back by keeping more in fp32.
BF16_TOL = {"deepsdf": 2e-2, "small": 2e-2, "ln_xyz": 5e-2}


def _bf16_case(name: str, seed: int) -> tuple[Decoder, int]:
    """A realistic random decoder of architecture ``name`` and its code size."""
    torch.manual_seed(seed)
    if name in ("deepsdf", "small"):
        spec = DecoderSpec.preset(name)
        dec, L = Decoder(spec), spec.code_size
    else:
        specs, _ = _official(name)
        dec, L = Decoder(DecoderSpec.from_specs(specs)), specs["CodeLength"]
    return _realistic_(dec, 11), L


@pytest.mark.parametrize("name", sorted(BF16_TOL))
def test_for_marching_bf16_error_is_bounded(name):
    dec, L = _bf16_case(name, 12)
    code = 0.3 * torch.randn(L)
    field = dec.bind(code)
    march = field.for_marching(torch.bfloat16)
    # xyz columns (and the 1-wide last layer) stay float32; the wide matmuls are bf16.
    assert march.wx0.dtype == torch.float32 and march.wh1.dtype == torch.bfloat16
    pts = torch.rand(4000, 3) * 2 - 1  # the unit cube DeepSDF shapes are normalised into
    with torch.no_grad():
        ref = field(pts)
        out = march(pts)
    assert out.dtype == torch.float32 and out.shape == ref.shape
    assert ref.std() > 0.02  # the random net is not trivially flat
    assert (out - ref).abs().max() < BF16_TOL[name]


@pytest.mark.parametrize("name", sorted(BF16_TOL))
def test_for_marching_bf16_fused_layers_give_the_unfused_values(name, monkeypatch):
    """oneDNN's fused matmul + bias + relu (CPU) is a speed-up only: bit for bit the values of
    addmm then relu, on every architecture (LayerNorm and xyz_in_all layers take the plain path)."""
    import dist_core.decoder as D

    if not D._HAS_FUSED_LINEAR:
        pytest.skip("no oneDNN fused linear in this torch build")
    dec, L = _bf16_case(name, 13)
    march = dec.bind(0.3 * torch.randn(L)).for_marching(torch.bfloat16)
    pts = torch.rand(5000, 3) * 2 - 1  # several chunks and a ragged tail
    fused = march(pts)
    monkeypatch.setattr(D, "_HAS_FUSED_LINEAR", False)
    assert torch.equal(fused, march(pts))


def test_bind_rejects_wrong_code_shape():
    dec = Decoder(DecoderSpec.preset("tiny"))
    with pytest.raises(ValueError, match=r"\[8\]"):
        dec.bind(torch.zeros(1, 8))


def test_bf16_supported_is_bool():
    assert isinstance(bf16_supported(), bool)
    assert isinstance(bf16_supported("cpu"), bool)
