"""dist-train: a tiny prior trains (loss falls), writes DeepSDF's layout that
Decoder.load reads, resumes where it stopped exactly as if never interrupted; DeepSDF's
reconstruction lowers its loss; prior_eval writes its report; the CLI runs."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

import dist_core as dc
from pipeline import CONFIG_DIR
from pipeline.priors import evaluate as prior_eval, samples as sdf_samples
from pipeline.priors.config import EvalConfig, compose
from pipeline.priors.fit import reconstruct
from pipeline.priors.train import train

TINY = [
    "prior=car", "prior.source.meshes=[]", "prior.source.train_seeds=[0,4]",
    "prior.source.test_seeds=[10000,10001]", "prior.samples.n=3000",
    "prior.samples.surface_resolution=64", "prior.decoder.code_size=8",
    "prior.decoder.dims=[32,32,32,32]", "prior.decoder.latent_in=[2]",
    "prior.training.scenes_per_batch=2", "prior.training.samples_per_scene=1024",
    "prior.training.lr_decoder=5e-3", "prior.training.lr_codes=5e-3",
    "prior.training.lr_halve_every=1000", "prior.training.code_reg_ramp=5",
    "prior.training.checkpoint_every=3", "prior.training.keep_snapshots=2",
    "prior.training.bf16=off", "prior.training.threads=1", "prior.training.max_minutes=null",
]


def tiny(out: Path, cache: Path, *extra: str):
    return compose([*TINY, f"out={out}", f"cache={cache}", *extra])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("prior")
    res = train(tiny(root / "prior", root / "cache", "prior.training.epochs=40"))
    return root, res


@pytest.mark.parametrize("name", sorted(p.stem for p in (CONFIG_DIR / "prior").glob("*.yaml")))
def test_committed_prior_configs_compose(name):
    cfg = compose([f"prior={name}", "out=x"])
    assert cfg.prior.name == name and cfg.prior.source.category in ("chair", "table", "sofa", "plane", "car")
    assert name.startswith(cfg.prior.source.category)
    lo, hi = cfg.prior.source.train_seeds
    tlo, thi = cfg.prior.source.test_seeds
    assert hi <= tlo or thi <= lo  # disjoint seed ranges
    assert thi - tlo >= 20
    if name in ("chair", "table"):
        assert cfg.prior.source.meshes and cfg.prior.source.meshes[0].validation
    if name == "chair_real":  # real validation from both sources, at least 8 chairs
        assert sum(len(m.validation) for m in cfg.prior.source.meshes) >= 8
        assert all(m.validation and m.mirror for m in cfg.prior.source.meshes)


def test_tiny_prior_trains_and_loads(trained):
    root, res = trained
    out = root / "prior"
    assert res.epoch == 40 and res.start_epoch == 1
    assert np.mean(res.losses[-5:]) < 0.8 * np.mean(res.losses[:5])
    dec = dc.Decoder.load(out)
    assert dec.epoch == 40 and dec.codes.shape == (4, 8)
    specs = json.loads((out / "specs.json").read_text())
    assert specs["CodeLength"] == 8 and specs["ClampingDistance"] == 0.1
    assert (out / "ModelParameters" / "latest.pth").exists()
    assert sorted(p.name for p in (out / "ModelParameters").glob("*.pth")) == ["39.pth", "40.pth", "latest.pth"]
    assert (out / "LatentCodes" / "40.pth").exists() and (out / "OptimizerParameters" / "latest.pth").exists()
    split = json.loads((out / "split.json").read_text())
    assert split["train"] == [f"car-{i:05d}" for i in range(4)]
    log = (out / "log.csv").read_text().splitlines()
    assert log[0].startswith("epoch,loss") and len(log) == 41
    cfg = OmegaConf.load(out / "config.yaml")
    assert cfg.prior.training.epochs == 40
    # The official key layout: DataParallel prefix, old weight-norm names.
    state = torch.load(out / "ModelParameters" / "latest.pth", weights_only=True)["model_state_dict"]
    assert all(k.startswith("module.") for k in state) and any(k.endswith("weight_g") for k in state)


def test_resume_continues_as_if_uninterrupted(tmp_path, trained):
    root, _ = trained
    cache = root / "cache"
    full = train(tiny(tmp_path / "full", cache, "prior.training.epochs=8"))
    first = train(tiny(tmp_path / "part", cache, "prior.training.epochs=5"))
    assert first.epoch == 5
    with open(tmp_path / "part" / "log.csv", "a") as f:  # a killed run logged past its checkpoint
        f.write("6,1,1,0,0,0,0,0\n")
    # Stopped at 5 with checkpoints at 3 and 5; the rerun with more epochs starts at 6.
    again = train(tiny(tmp_path / "part", cache, "prior.training.epochs=8"))
    assert again.start_epoch == 6 and again.epoch == 8
    a, b = dc.Decoder.load(tmp_path / "full"), dc.Decoder.load(tmp_path / "part")
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        torch.testing.assert_close(x, y, msg=k)
    torch.testing.assert_close(a.codes, b.codes)
    rows = (tmp_path / "part" / "log.csv").read_text().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in rows] == list(range(1, 9))
    # A run that is already complete does nothing.
    assert train(tiny(tmp_path / "part", cache, "prior.training.epochs=8")).losses == []
    with pytest.raises(ValueError, match="other shapes"):
        train(tiny(tmp_path / "part", cache, "prior.training.epochs=9", "prior.source.train_seeds=[1,5]"))


def test_reconstruction_lowers_the_loss(trained):
    root, _ = trained
    dec = dc.Decoder.load(root / "prior")
    cfg = compose([*TINY, "out=x"]).prior.samples
    shape_samples = sorted((root / "cache" / "car").glob("car-00001-*.npz"))[0]
    pos, neg = sdf_samples.load(shape_samples)
    code, losses = reconstruct(dec, pos, neg, EvalConfig(iters=60, samples_per_iter=2000))
    assert code.shape == (8,) and cfg.n == 3000
    assert np.mean(losses[-5:]) < np.mean(losses[:5])


def test_prior_eval_writes_its_report(trained, tmp_path):
    root, _ = trained
    cfg = EvalConfig(n_test=1, n_train=2, iters=5, samples_per_iter=1000, samples=2000,
                     resolution=32, chamfer_points=2000, grid=2)
    rep = prior_eval.evaluate(root / "prior", cfg, cache=root / "cache", out=tmp_path)
    assert set(rep["chamfer_x1000"]) == {"test", "validation", "train", "mean shape",
                                         "mean shape (validation)"}
    assert 0 < rep["shipped_mb"] <= rep["files_mb"]
    assert rep["chamfer_x1000"]["test"]["n"] == 1 and rep["chamfer_x1000"]["train"]["n"] == 2
    assert rep["render_seconds_128_dist"] > 0
    md = (tmp_path / "report.md").read_text()
    assert "| test | 1" in md and "mean shape" in md
    assert json.loads((tmp_path / "report.json").read_text())["category"] == "car"


def test_cli_runs(tmp_path, trained):
    root, _ = trained
    exe = Path(sys.executable).parent / "dist-train"
    args = [str(exe), *TINY, f"out={tmp_path / 'cli'}", f"cache={root / 'cache'}", "prior.training.epochs=2"]
    r = subprocess.run(args, capture_output=True, text=True, timeout=120, cwd=CONFIG_DIR.parent)
    assert r.returncode == 0, r.stderr
    assert dc.Decoder.load(tmp_path / "cli").epoch == 2
    assert not (tmp_path / "cli" / ".hydra").exists()


def test_a_mesh_folder_alone_is_a_source(tmp_path):
    import trimesh

    meshes = tmp_path / "meshes"
    meshes.mkdir()
    for i in range(3):
        trimesh.creation.box((1, 0.5 + 0.3 * i, 0.8)).export(meshes / f"box{i}.ply")
    cfg = compose([*TINY, f"out={tmp_path / 'out'}", f"cache={tmp_path / 'cache'}",
                   "prior.source.procedural=false", "prior.training.epochs=2",
                   f"prior.source.meshes=[{{folder: {meshes}, validation: [box2]}}]"])
    res = train(cfg)
    split = json.loads((tmp_path / "out" / "split.json").read_text())
    assert split["train"] == ["meshes/box0", "meshes/box1"] and split["validation"] == ["meshes/box2"]
    assert dc.Decoder.load(tmp_path / "out").codes.shape == (2, 8) and res.epoch == 2
    ev = EvalConfig(iters=3, samples_per_iter=500, samples=1500, resolution=24, chamfer_points=500)
    rep = prior_eval.evaluate(tmp_path / "out", ev, out=tmp_path / "report")
    c = rep["chamfer_x1000"]
    assert c["validation"]["n"] == 1 and c["train"]["n"] == 2 and c["test"]["n"] == 0
    assert rep["validation_by_source"]["meshes"]["n"] == 1
    md = (tmp_path / "report" / "report.md").read_text()
    assert "| validation: meshes | 1 |" in md and "| meshes/box2 |" in md


SHIPPED = sorted(p.parent.name for p in (Path(__file__).resolve().parent.parent / "models").glob("*/specs.json"))


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_prior_loads_and_its_report_matches_it(name):
    """Each committed prior: DeepSDF layout loads, <= 4 MB shipped, trained with its committed
    config, and its report was made from these weights (same decoder, >= 20 held-out shapes)."""
    import dist_core as dc
    from pipeline.priors.load import prior_path

    root = prior_path(name)
    dec = dc.Decoder.load(root)
    shipped = sum((root / f).stat().st_size for f in ("specs.json", "ModelParameters/latest.pth", "LatentCodes/latest.pth"))
    assert shipped <= 4 * 2**20
    cfg = OmegaConf.load(root / "config.yaml")
    committed = OmegaConf.load(Path(__file__).resolve().parent.parent / "configs" / "prior" / f"{name}.yaml")
    assert OmegaConf.to_container(cfg.prior.decoder) == OmegaConf.to_container(committed.decoder)
    assert cfg.prior.training.epochs == committed.training.epochs
    rep = json.loads((root / "report.json").read_text())
    assert rep["parameters"] == sum(p.numel() for p in dec.parameters())
    assert rep["chamfer_x1000"]["test"]["n"] >= 20 and rep["chamfer_x1000"]["test"]["failed"] == 0
    assert dec.epoch == cfg.prior.training.epochs
    with torch.no_grad():
        f = dec.bind(dec.codes[0])(torch.rand(64, 3) * 2 - 1)
    assert torch.isfinite(f).all()


def test_mesh_repeat_draws_a_folder_more_often(tmp_path):
    """``repeat`` weights a folder's training meshes in each epoch's draws; validation
    meshes are never drawn; repeat < 1 is an error."""
    import trimesh

    from pipeline.priors.config import MeshFolderConfig, SourceConfig
    from pipeline.priors.shapes.sources import resolve_sources

    meshes = tmp_path / "meshes"
    meshes.mkdir()
    for i in range(3):
        trimesh.creation.box((1, 0.5 + 0.3 * i, 0.8)).export(meshes / f"box{i}.ply")
    src = SourceConfig(category="car", train_seeds=[0, 2], test_seeds=[10000, 10001],
                       meshes=[MeshFolderConfig(folder=str(meshes), validation=["box2"], repeat=3)])
    split = resolve_sources(src)
    assert [s.name for s in split.train] == ["car-00000", "car-00001", "meshes/box0", "meshes/box1"]
    assert split.repeats == [1, 1, 3, 3] and [s.name for s in split.validation] == ["meshes/box2"]
    src.meshes[0].repeat = 0
    with pytest.raises(ValueError, match="repeat"):
        resolve_sources(src)
    cfg = compose([*TINY, f"out={tmp_path / 'out'}", f"cache={tmp_path / 'cache'}", "prior.source.train_seeds=[0,2]",
                   "prior.training.epochs=2", f"prior.source.meshes=[{{folder: {meshes}, validation: [box2], repeat: 3}}]"])
    assert train(cfg).epoch == 2
    assert dc.Decoder.load(tmp_path / "out").codes.shape == (4, 8)  # one code per shape, not per draw


def test_warm_start_takes_the_weights_and_the_codes_of_shared_shapes(tmp_path, trained):
    """``init_from``: the decoder starts as the base prior, each shape the base trained on starts
    from its learned code (found by name, wherever it is in the new list), new shapes start
    fresh; another architecture is refused; a run started so trains on."""
    from pipeline.errors import InputError
    from pipeline.priors.train import warm_start

    root, _ = trained
    base = dc.Decoder.load(root / "prior")  # trained on car-00000..00003
    dec = dc.Decoder(base.spec)
    emb = torch.nn.Embedding(3, base.code_size)
    fresh = emb.weight.detach().clone()
    assert warm_start(dec, emb, ["car-00003", "car-00009", "car-00001"], str(root / "prior")) == 2
    for (k, x), (_, y) in zip(base.state_dict().items(), dec.state_dict().items()):
        torch.testing.assert_close(x, y, msg=k)
    torch.testing.assert_close(emb.weight[0], base.codes[3])
    torch.testing.assert_close(emb.weight[2], base.codes[1])
    torch.testing.assert_close(emb.weight[1], fresh[1])
    small = dc.Decoder(dc.DecoderSpec(code_size=base.code_size, dims=(16, 16, 16, 16), latent_in=(2,)))
    with pytest.raises(InputError, match="another architecture"):
        warm_start(small, emb, ["car-00000"], str(root / "prior"))
    with pytest.raises(InputError, match="no trained prior here"):
        warm_start(dec, emb, ["car-00000"], str(tmp_path))
    res = train(tiny(tmp_path / "warm", root / "cache", "prior.training.epochs=2", "prior.source.train_seeds=[2,6]",
                     f"prior.training.init_from={root / 'prior'}"))
    assert res.epoch == 2 and np.isfinite(res.losses).all()
    # Starting over into the prior it starts from would delete that prior first: refused.
    with pytest.raises(InputError, match="own output folder"):
        train(tiny(tmp_path / "warm", root / "cache", "prior.training.epochs=2", "resume=false",
                   f"prior.training.init_from={tmp_path / 'warm'}"))
    assert (tmp_path / "warm" / "ModelParameters" / "latest.pth").exists()
