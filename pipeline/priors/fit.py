"""Fitting a DeepSDF code to SDF samples, and the loss that trains and fits priors.

``reconstruct`` is DeepSDF's reconstruction protocol (Park et al. 2019): the decoder fixed,
one code fitted by Adam to samples of a shape's signed distance.
"""
from __future__ import annotations

import zlib

import numpy as np
import torch

import dist_core as dc

from .config import EvalConfig


def use_bf16(mode: str, device: torch.device | str = "cpu") -> bool:
    mode = str(mode).lower()
    if mode in ("auto",):
        return dc.bf16_supported(device)
    if mode in ("on", "true"):
        return True
    if mode in ("off", "false"):
        return False
    raise ValueError(f"bf16 must be auto, on or off, got {mode!r}")


def clamped_l1(pred: torch.Tensor, target: torch.Tensor, clamp: float) -> torch.Tensor:
    """DeepSDF's loss, mean |clamp(pred) - clamp(target)| over pred, target [P].

    The value is DeepSDF's; the prediction's clamp passes the gradient straight through,
    because a plain clamp has none where the prediction is outside the band and the target
    inside it, and a fresh small decoder can start with every output there (the tiny
    preset's sit at ~0.16) and never move."""
    p = pred + (pred.clamp(-clamp, clamp) - pred).detach()
    return (p - target.clamp(-clamp, clamp)).abs().mean()


def name_seed(name: str) -> int:
    """A shape's own seed for its code fit (``reconstruct``), the same wherever the shape is in
    a list: with job-index seeds a validation figure moved by 0.8 to 2.2 when shapes were
    added before it."""
    return zlib.crc32(name.encode())


def reconstruct(dec: dc.Decoder, pos: np.ndarray, neg: np.ndarray, cfg: EvalConfig,
                clamp: float = 0.1, seed: int = 0) -> tuple[torch.Tensor, list[float]]:
    """DeepSDF's code fit to SDF samples (pos [P, 4], neg [N, 4] rows x, y, z, sdf):
    (code [L], loss of every iteration). The decoder stays fixed, in eval mode; the fit runs
    on the decoder's device (the random draws on the CPU: the same on every device)."""
    gen = torch.Generator().manual_seed(seed)
    dev = next(dec.parameters()).device
    dec.eval()
    for prm in dec.parameters():
        prm.requires_grad_(False)
    pos_t, neg_t = torch.from_numpy(pos).to(dev), torch.from_numpy(neg).to(dev)
    code = (torch.randn(dec.code_size, generator=gen) * cfg.code_init_std).to(dev).requires_grad_(True)
    opt = torch.optim.Adam([code], lr=cfg.lr)
    field = dec.bind(code)
    half = cfg.samples_per_iter // 2
    bf16 = use_bf16(cfg.bf16, dev)
    losses = []
    for it in range(cfg.iters):
        if it == cfg.iters // 2:
            opt.param_groups[0]["lr"] = cfg.lr * 0.1
        # A set smaller than its half of the batch is taken whole: the exact mean that draws
        # with replacement only estimate (sparse depth: 20 points give 60 samples). Each half
        # weighs the same, as in DeepSDF's equal halves.
        parts = [t if len(t) <= half else t[torch.randint(len(t), (half,), generator=gen).to(dev)] for t in (pos_t, neg_t) if len(t)]
        rows = torch.cat(parts)
        with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16 and it < cfg.iters - cfg.fp32_iters):
            pred = field(rows[:, :3]).float()
        split = list(torch.split(torch.stack([pred, rows[:, 3]]), [len(t) for t in parts], 1))
        loss = sum(clamped_l1(pp, tt, clamp) for pp, tt in split) / len(split) + cfg.code_reg * code.pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.item())
    for prm in dec.parameters():
        prm.requires_grad_(True)
    return code.detach(), losses
