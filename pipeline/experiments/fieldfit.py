"""Fit a DeepSDF decoder to one analytic field (the benchmark's stand-in for a trained prior).

The point is a network with the paper's size and cost whose surface we know exactly, so
the tracer's accuracy can be measured against the analytic truth as well as against itself.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch

import dist_core as dc


@dataclass
class FitConfig:
    iters: int = 600
    batch: int = 8192
    lr: float = 2e-3
    clamp: float = 0.1  # DeepSDF's clamping distance
    near_std: tuple[float, float] = (0.0707, 0.0224)  # sqrt of DeepSDF's 0.005 and 0.0005
    uniform_frac: float = 0.2
    seed: int = 0
    bf16: bool = True  # autocast where the CPU supports it: ~3x faster fitting


def surface_points(field, n: int, gen: torch.Generator) -> torch.Tensor:
    """Points on the zero set of a distance field [n, 3], by projecting x - f(x) grad f(x)."""
    out = []
    while sum(len(p) for p in out) < n:
        x = (torch.rand(4 * n, 3, generator=gen) * 2 - 1).requires_grad_(True)
        f = field(x)
        (g,) = torch.autograd.grad(f.sum(), x)
        with torch.no_grad():
            p = x - f[:, None] * g
            # Projection is exact for one convex part; keep points the union agrees are on it.
            keep = field(p).abs() < 1e-4
            out.append(p[keep])
    return torch.cat(out)[:n]


def fit(field, spec: dc.DecoderSpec, cfg: FitConfig, progress=None) -> tuple[dc.Decoder, torch.Tensor, dict]:
    """Train decoder weights (code fixed at 0) so that decoder(0, x) ~ clamp(field(x))."""
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    dec = dc.Decoder(spec)
    code = torch.zeros(spec.code_size)
    surf = surface_points(field, 200_000, gen)
    opt = torch.optim.Adam(dec.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.iters, eta_min=cfg.lr * 0.05)
    use_bf16 = cfg.bf16 and dc.bf16_supported("cpu")
    n_uni = int(cfg.batch * cfg.uniform_frac)
    n_near = (cfg.batch - n_uni) // 2
    t0 = time.perf_counter()
    dec.train()
    for it in range(cfg.iters):
        idx = torch.randint(0, len(surf), (2 * n_near,), generator=gen)
        s = surf[idx]
        std = torch.cat([torch.full((n_near, 1), cfg.near_std[0]), torch.full((n_near, 1), cfg.near_std[1])])
        x = torch.cat([s + torch.randn(s.shape, generator=gen) * std, torch.rand(n_uni, 3, generator=gen) * 2 - 1])
        with torch.no_grad():
            target = field(x).clamp(-cfg.clamp, cfg.clamp)
        inp = torch.cat([code.expand(len(x), -1), x], -1)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=use_bf16):
            pred = dec(inp)[:, 0]
        # Unclamped prediction against the clamped target: DeepSDF's clamped L1 has no gradient
        # where a fresh network starts outside the band.
        loss = (pred.float() - target).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if progress:
            progress(it, loss.item())
    dec.eval()
    return dec, code, {"seconds": time.perf_counter() - t0, "final_loss": loss.item(), "bf16": use_bf16}


def cached_fit(field, spec: dc.DecoderSpec, cfg: FitConfig, cache: Path, progress=None):
    """``fit`` once per (spec, cfg) and reuse the DeepSDF-layout checkpoint in ``cache``."""
    if (cache / "specs.json").exists():
        dec = dc.Decoder.load(cache)
        return dec, dec.codes[0], {"cached": True}
    dec, code, info = fit(field, spec, cfg, progress)
    dec.save(cache, codes=code[None])
    return dec, code, info
