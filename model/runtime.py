"""Run-time choices that depend on the machine: threads and precision (bf16 only where it is fast)."""

from __future__ import annotations

import functools
import os
import platform

import torch

__all__ = ["cpu_info", "has_amx", "choose_precision", "autocast"]


@functools.lru_cache(maxsize=1)
def cpu_info() -> dict:
    """Model name and the flags that matter for precision choice (from /proc/cpuinfo on Linux)."""
    name, flags = platform.processor() or "unknown", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and name in ("unknown", "", "x86_64"):
                    name = line.split(":", 1)[1].strip()
                elif line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except OSError:
        pass
    return {"model": name, "cores": os.cpu_count(), "amx_bf16": "amx_bf16" in flags,
            "avx512_bf16": "avx512_bf16" in flags, "avx512f": "avx512f" in flags, "avx2": "avx2" in flags}


def has_amx() -> bool:
    return bool(cpu_info()["amx_bf16"])


def choose_precision(requested: str = "auto", device: str | torch.device = "cpu") -> str:
    """"fp32" or "bf16". "auto": bf16 on CUDA and on CPUs with AMX-BF16 (several times faster there); fp32 on
    AVX2/AVX-512-only CPUs, where bf16 convolutions are as slow or fall back to a 7-400x slower path."""
    if requested not in ("auto", "fp32", "bf16"):
        raise ValueError(f"precision must be auto, fp32 or bf16, got {requested!r}")
    if requested != "auto":
        return requested
    if torch.device(device).type == "cuda":
        return "bf16"
    return "bf16" if has_amx() else "fp32"


def autocast(precision: str, device: str | torch.device = "cpu"):
    dev = torch.device(device).type
    return torch.autocast(dev, dtype=torch.bfloat16, enabled=(precision == "bf16"))
