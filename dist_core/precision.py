"""Which low-precision arithmetic is fast where: the probe behind ``march_dtype="auto"``.

A bf16 march only pays off where the hardware multiplies bf16 natively; elsewhere it is
emulated and slower than float32, so callers ask here before choosing a dtype.
"""
from __future__ import annotations

import functools

import torch


@functools.lru_cache(maxsize=None)
def _cpu_has_bf16_isa() -> bool:
    if "AVX512" not in torch.backends.cpu.get_cpu_capability():
        return False
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return bool(flags & {"avx512_bf16", "amx_bf16"})
    except OSError:
        pass
    return False


def bf16_supported(device: torch.device | str = "cpu") -> bool:
    """Whether bf16 matmuls are fast natively on ``device`` (CPU: AVX512-BF16 or AMX)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        return _cpu_has_bf16_isa()
    return False
