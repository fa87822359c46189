"""`dist-train`: DeepSDF auto-decoder training of a category prior (Hydra app).

    dist-train prior=chair out=models/chair                 # the committed config
    dist-train prior=sofa out=runs/sofa prior.training.epochs=50 prior.samples.n=20000
    dist-train prior=chair out=runs/c prior.source.procedural=false   # its mesh folders only
    dist-train prior=chair out=runs/mine prior.source.procedural=false \
        'prior.source.meshes=[{folder: my/meshes, validation: [a, b]}]'   # any mesh folder

Rerunning with the same ``out`` resumes from ``ModelParameters/latest.pth``, the last
checkpoint (``resume=false`` starts over); epochs after it, from a run that was killed,
are run again and their log rows replaced. Output, in DeepSDF's experiment layout so ``dist_core.Decoder.load(out)`` reads
it like an official checkpoint:

    out/specs.json                      network (CodeLength, NetworkSpecs) + training specs
    out/ModelParameters/{latest,<epoch>}.pth
    out/LatentCodes/{latest,<epoch>}.pth        one code per training shape, split.json order
    out/OptimizerParameters/latest.pth  Adam state, epoch, seconds trained (for resuming)
    out/split.json                      training shape names (code order), validation, test
    out/config.yaml                     the resolved config
    out/log.csv                         one row per epoch

Training follows DeepSDF (Park et al. 2019), scaled to CPU-sized data: per batch
``scenes_per_batch`` shapes x ``samples_per_scene`` samples (half sdf > 0, half <= 0);
L1 between the prediction and the target, both clamped to +-clamp (``clamped_l1``: same
value, a gradient that does not vanish outside the band); code regulariser
``code_reg * min(1, epoch / code_reg_ramp) * mean ||z||``; codes an embedding with max norm
``code_max_norm`` initialised N(0, (code_init_std / sqrt(L))^2); Adam with the decoder and
the codes as two parameter groups, both rates halved every ``lr_halve_every`` epochs;
optional bf16 autocast of the decoder (``training.bf16``).
Batches are drawn from a generator seeded by (seed, epoch), so a resumed run draws what the
uninterrupted one would have.
"""
from __future__ import annotations

import csv
import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

import dist_core as dc

from . import samples as sdf_samples
from .config import PriorConfig, TrainApp, TrainingConfig
from .fit import clamped_l1, use_bf16
from .shapes.sources import resolve_sources

LOG_COLUMNS = ["epoch", "loss", "sdf_loss", "reg_loss", "lr_decoder", "lr_codes",
               "epoch_seconds", "train_seconds"]


# -- training ---------------------------------------------------------------------------------

Progress = Callable[..., None]  # progress(label, completed, total, note="")


def _lrs(t: TrainingConfig, epoch: int) -> tuple[float, float]:
    f = 0.5 ** ((epoch - 1) // t.lr_halve_every)
    return t.lr_decoder * f, t.lr_codes * f


def _batch(pos: list[torch.Tensor], neg: list[torch.Tensor], scenes: torch.Tensor, per_scene: int,
           gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Half positive, half negative samples of each scene, with replacement (DeepSDF):
    (rows [B * S, 4], scene index [B * S])."""
    half = per_scene // 2
    rows = []
    for s in scenes.tolist():
        for part in (pos[s], neg[s]):
            src = part if len(part) else (pos[s] if len(pos[s]) else neg[s])
            rows.append(src[torch.randint(len(src), (half,), generator=gen)])
    return torch.cat(rows), scenes.repeat_interleave(2 * half)


def _specs_extras(p: PriorConfig) -> dict:
    t = p.training
    return {
        "Description": f"dist-recon prior '{p.name}' ({p.source.category})",
        "TrainSplit": "split.json",
        "NumEpochs": t.epochs,
        "SnapshotFrequency": t.checkpoint_every,
        "LearningRateSchedule": [
            {"Type": "Step", "Initial": t.lr_decoder, "Interval": t.lr_halve_every, "Factor": 0.5},
            {"Type": "Step", "Initial": t.lr_codes, "Interval": t.lr_halve_every, "Factor": 0.5}],
        "SamplesPerScene": t.samples_per_scene,
        "ScenesPerBatch": t.scenes_per_batch,
        "ClampingDistance": t.clamp,
        "CodeRegularization": True,
        "CodeRegularizationLambda": t.code_reg,
        "CodeBound": t.code_max_norm,
        "CodeInitStdDev": t.code_init_std,
    }


def _save(out: Path, dec: dc.Decoder, codes: torch.Tensor, opt, epoch: int, seconds: float,
          keep: int) -> None:
    dec.save(out, codes=codes, epoch=epoch)
    (out / "OptimizerParameters").mkdir(exist_ok=True)
    tmp = out / "OptimizerParameters" / "latest.tmp"
    torch.save({"epoch": epoch, "optimizer_state_dict": opt.state_dict(), "train_seconds": seconds}, tmp)
    tmp.replace(out / "OptimizerParameters" / "latest.pth")
    for sub in ("ModelParameters", "LatentCodes"):
        shutil.copyfile(out / sub / "latest.pth", out / sub / f"{epoch}.pth")
        snaps = sorted((int(p.stem) for p in (out / sub).glob("*.pth") if p.stem.isdigit()))
        for e in snaps[: max(0, len(snaps) - keep)]:
            (out / sub / f"{e}.pth").unlink()


def warm_start(dec: dc.Decoder, emb: torch.nn.Embedding, names: list[str], prior: str,
               out: Path | None = None) -> int:
    """Start ``dec`` from the prior in ``prior`` and each code of ``emb`` [len(names), L] whose
    shape (by name) that prior trained on from its learned code; the number of codes copied.
    A prior of another architecture, or one that is the run's fresh output folder ``out``
    (starting over there deletes it), is an InputError."""
    from ..errors import InputError
    from .config import mesh_folder

    root = mesh_folder(prior)  # the same path rule as mesh folders: relative from the repository
    if out is not None and root.resolve() == out.resolve():
        raise InputError(out, "prior.training.init_from is this run's own output folder; train into another out")
    if not (root / "specs.json").is_file():
        raise InputError(root, "no trained prior here (specs.json missing) for prior.training.init_from")
    base = dc.Decoder.load(root)
    if base.spec != dec.spec:
        raise InputError(root, f"prior.training.init_from: another architecture ({list(base.spec.dims)}, code "
                               f"{base.spec.code_size}) than this run's ({list(dec.spec.dims)}, code {dec.spec.code_size})")
    dec.load_state_dict(base.state_dict())
    base_names = json.loads((root / "split.json").read_text())["train"]
    where = {n: i for i, n in enumerate(base_names)}
    copied = 0
    with torch.no_grad():
        for i, n in enumerate(names):
            if n in where:
                emb.weight[i] = base.codes[where[n]].to(emb.weight)
                copied += 1
    return copied


@dataclass
class TrainResult:
    out: Path
    epoch: int  # epochs completed
    start_epoch: int  # first epoch this call ran (1 + the resumed epoch)
    losses: list[float]  # mean loss of each epoch this call ran
    train_seconds: float  # total, over all resumed parts


def train(cfg: DictConfig | TrainApp, progress: Progress | None = None) -> TrainResult:
    """Train (or resume) the prior ``cfg.prior`` into ``cfg.out``; returns what it did."""
    app: TrainApp = OmegaConf.to_object(cfg) if isinstance(cfg, DictConfig) else cfg
    p, t = app.prior, app.prior.training
    out = Path(app.out)
    out.mkdir(parents=True, exist_ok=True)
    if t.threads:
        torch.set_num_threads(int(t.threads))
    progress = progress or (lambda *a, **k: None)
    from ..config import torch_device  # pipeline.config imports this package's schema

    dev = torch_device(app)

    split = resolve_sources(p.source)
    names = [s.name for s in split.train]
    samp = p.samples.sampling()
    pos, neg = [], []
    for i, shape in enumerate(split.train):
        a, b = sdf_samples.load(sdf_samples.cached(shape, samp, Path(app.cache).expanduser()))
        pos.append(torch.from_numpy(a))
        neg.append(torch.from_numpy(b))
        progress("samples", i + 1, len(split.train))

    spec = p.decoder.spec()
    torch.manual_seed(t.seed)
    dec = dc.Decoder(spec)
    L = spec.code_size
    emb = torch.nn.Embedding(len(names), L, max_norm=t.code_max_norm)
    torch.nn.init.normal_(emb.weight, 0.0, t.code_init_std / L ** 0.5)
    # Initialised on the CPU (the same start on every device), trained on ``dev``; the
    # samples stay in CPU memory and each batch moves over.
    dec.to(dev)
    emb.to(dev)
    opt = torch.optim.Adam([{"params": dec.parameters(), "lr": t.lr_decoder},
                            {"params": emb.parameters(), "lr": t.lr_codes}])

    start, seconds = 0, 0.0
    latest = out / "ModelParameters" / "latest.pth"
    if app.resume and latest.exists():
        saved = json.loads((out / "split.json").read_text())["train"]
        if saved != names:
            raise ValueError(f"{out} was trained on other shapes; use another out or resume=false")
        prev = dc.Decoder.load(out)
        if prev.spec != spec:
            raise ValueError(f"{out} holds another architecture; use another out or resume=false")
        dec.load_state_dict(prev.state_dict())
        emb.weight.data.copy_(prev.codes)
        state = torch.load(out / "OptimizerParameters" / "latest.pth", map_location=dev, weights_only=True)
        opt.load_state_dict(state["optimizer_state_dict"])
        start, seconds = int(state["epoch"]), float(state["train_seconds"])
    else:
        if t.init_from:  # before the start-over below deletes anything
            warm_start(dec, emb, names, t.init_from, out)
        for stale in ("ModelParameters", "LatentCodes", "OptimizerParameters"):
            shutil.rmtree(out / stale, ignore_errors=True)
        (out / "log.csv").unlink(missing_ok=True)
        (out / "specs.json").unlink(missing_ok=True)
    (out / "specs.json").write_text(json.dumps({**_specs_extras(p), **spec.to_specs()}, indent=2))
    (out / "split.json").write_text(json.dumps({
        "category": p.source.category, "train": names,
        "validation": [s.name for s in split.validation], "test": [s.name for s in split.test]}, indent=2))
    (out / "config.yaml").write_text(OmegaConf.to_yaml(OmegaConf.structured(app)))

    bf16 = use_bf16(t.bf16, dev)
    old_rows = (out / "log.csv").read_text().splitlines()[1:] if start else []
    losses: list[float] = []
    epoch = start
    # an epoch draws each shape `repeat` times (DeepSDF: once), in a fresh random order
    draws = torch.repeat_interleave(torch.arange(len(names)), torch.tensor(split.repeats))
    n_batches = -(-len(draws) // t.scenes_per_batch)
    with open(out / "log.csv", "w", newline="") as logf:
        log = csv.writer(logf)
        log.writerow(LOG_COLUMNS)
        logf.writelines(r + "\n" for r in old_rows if int(r.split(",")[0]) <= start)
        dec.train()
        for epoch in range(start + 1, t.epochs + 1):
            if t.max_minutes is not None and seconds >= 60 * t.max_minutes:
                epoch -= 1
                break
            t0 = time.perf_counter()
            lr_d, lr_c = _lrs(t, epoch)
            opt.param_groups[0]["lr"], opt.param_groups[1]["lr"] = lr_d, lr_c
            gen = torch.Generator().manual_seed(t.seed * 1_000_003 + epoch)
            torch.manual_seed(t.seed * 1_000_003 + epoch)  # dropout masks
            reg_w = t.code_reg * min(1.0, epoch / t.code_reg_ramp)
            tot = np.zeros(3)
            for scenes in draws[torch.randperm(len(draws), generator=gen)].split(t.scenes_per_batch):
                rows, idx = _batch(pos, neg, scenes, t.samples_per_scene, gen)
                rows, idx = rows.to(dev), idx.to(dev)
                z = emb(idx)  # [B * S, L]
                with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
                    pred = dec(torch.cat([z, rows[:, :3]], 1))[:, 0]
                sdf_loss = clamped_l1(pred.float(), rows[:, 3], t.clamp)
                reg = reg_w * z.norm(dim=1).mean()
                loss = sdf_loss + reg
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                tot += [loss.item(), sdf_loss.item(), reg.item()]
            tot /= n_batches
            dt = time.perf_counter() - t0
            seconds += dt
            losses.append(float(tot[0]))
            log.writerow([epoch, *(f"{v:.6g}" for v in tot), f"{lr_d:.3g}", f"{lr_c:.3g}",
                          f"{dt:.3f}", f"{seconds:.1f}"])
            logf.flush()
            if epoch % t.checkpoint_every == 0 or epoch == t.epochs:
                _save(out, dec, emb.weight.detach().cpu(), opt, epoch, seconds, t.keep_snapshots)
            progress("train", epoch, t.epochs, f"loss {tot[0]:.5f}")
    if epoch > start and not (out / "ModelParameters" / f"{epoch}.pth").exists():
        _save(out, dec, emb.weight.detach().cpu(), opt, epoch, seconds, t.keep_snapshots)
    return TrainResult(out, epoch, start + 1, losses, seconds)


# -- CLI --------------------------------------------------------------------------------------

def _run(cfg: DictConfig) -> None:
    from ..console import Bars, error, say
    from ..errors import InputError
    from .shapes.meshes import MeshError

    try:
        with Bars(transient=False) as bars:
            res = train(cfg, bars.update)
    except (MeshError, InputError) as e:
        error("dist-train", str(e))
        sys.exit(2)
    say(f"{res.out}: epoch {res.epoch} (ran {res.start_epoch}..{res.epoch}), {res.train_seconds / 60:.1f} min trained")


def main() -> None:
    import hydra

    from .. import CONFIG_DIR

    hydra.main(version_base=None, config_path=str(CONFIG_DIR), config_name="train")(_run)()


if __name__ == "__main__":
    main()
