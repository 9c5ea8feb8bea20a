"""The project's one precision policy, and the machine facts it depends on (CPU class, threads).

Rules (inference, training, the bench and the service all resolve precision here):

- **SPEC-exact quantities are float32, outside autocast**, whatever precision the networks ran in: unit sun
  directions, probabilities that sum to 1, energies, clamps. Functions computing them are wrapped in
  :func:`exact` (autocast off, bf16 / fp16 tensor arguments cast to float32).
- **Inference** (a quality mode's ``precision="auto"``): bf16 autocast for a mode only on a device class listed
  in :data:`MEASURED` whose entry chose bf16 for that mode, i.e. where ``python -m model.bench`` measured bf16
  faster there and its drift (relative change of the held-out sun E_ang mean and local RMSE, fp32 -> bf16) is at
  most :data:`DRIFT_LIMIT`; everywhere else fp32. Each entry keeps the figures it was decided from.
- **Training** ``auto``: fp32 unless the interleaved probe at the start of a run (:func:`probe_training`,
  at least 3 pairs of steps) finds bf16 at least :data:`TRAIN_BF16_MIN_SPEEDUP` times faster; both timings are
  logged and kept in the run.
- ``URBANLIGHT_PRECISION`` (``fp32`` / ``bf16``) replaces every ``auto`` (not an explicit choice): tests pin
  fp32 with it, and ``URBANLIGHT_PRECISION=bf16`` reproduces a bf16 machine's code paths on any CPU;
  ``URBANLIGHT_CPU_CLASS`` (e.g. ``amx``) makes ``auto`` resolve as on that CPU class.
"""

from __future__ import annotations

import functools
import os
import platform
import statistics
import time
from typing import Callable

import torch

__all__ = ["cpu_info", "has_amx", "cpu_class", "choose_precision", "autocast", "exact", "MEASURED", "DRIFT_LIMIT",
           "TRAIN_BF16_MIN_SPEEDUP", "PRECISION_ENV", "PRECISIONS", "policy", "probe_training", "base_mode",
           "CPU_CLASS_ENV", "CPU_CLASSES"]

PRECISIONS = ("auto", "fp32", "bf16")
PRECISION_ENV = "URBANLIGHT_PRECISION"
CPU_CLASS_ENV = "URBANLIGHT_CPU_CLASS"
CPU_CLASSES = ("amx", "amd_avx512_bf16", "intel_avx512_bf16", "avx512", "avx2", "other")
DRIFT_LIMIT = 0.02
"""Largest relative change of the held-out sun E_ang mean and of the local RMSE (fp32 -> bf16) a bf16 mode may have."""
TRAIN_BF16_MIN_SPEEDUP = 1.2
"""Training ``auto`` picks bf16 only where the probe's fp32 step time / bf16 step time is at least this."""


@functools.lru_cache(maxsize=1)
def cpu_info() -> dict:
    """Model name and the flags that matter for precision choice (from /proc/cpuinfo on Linux)."""
    name, flags = platform.processor() or "unknown", set()
    family = model = vendor = None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and name in ("unknown", "", "x86_64"):
                    name = line.split(":", 1)[1].strip()
                elif line.startswith("cpu family") and family is None:
                    family = int(line.split(":", 1)[1])
                elif line.startswith("model") and not line.startswith("model name") and model is None:
                    model = int(line.split(":", 1)[1])
                elif line.startswith("vendor_id") and vendor is None:
                    vendor = line.split(":", 1)[1].strip()
                elif line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    break
    except (OSError, ValueError):
        pass
    return {"model": name, "cores": os.cpu_count(), "vendor": vendor, "family": family, "model_number": model,
            "amx_bf16": "amx_bf16" in flags, "avx512_bf16": "avx512_bf16" in flags, "avx512f": "avx512f" in flags,
            "avx2": "avx2" in flags}


def has_amx() -> bool:
    return bool(cpu_info()["amx_bf16"])


def cpu_class() -> str:
    """The CPU's precision class: "amx" (AMX-BF16); "amd_avx512_bf16" / "intel_avx512_bf16" (AVX-512 with the
    avx512_bf16 dot products, no AMX: apart, as bf16 measured faster than fp32 on an AMD Zen 4 and slower on an
    Intel Xeon); "avx512"; "avx2" or "other". ``URBANLIGHT_CPU_CLASS`` replaces it (to reproduce another class's
    choices on any CPU, e.g. ``amx``); else :func:`has_amx` decides first (patching it simulates an AMX machine)."""
    forced = os.environ.get(CPU_CLASS_ENV, "").strip()
    if forced:
        if forced not in CPU_CLASSES:
            raise ValueError(f"{CPU_CLASS_ENV} must be one of {', '.join(CPU_CLASSES)}, got {forced!r}")
        return forced
    if has_amx():
        return "amx"
    ci = cpu_info()
    if ci["avx512f"]:
        if ci["avx512_bf16"]:
            return "amd_avx512_bf16" if ci.get("vendor") == "AuthenticAMD" else "intel_avx512_bf16"
        return "avx512"
    return "avx2" if ci["avx2"] else "other"


MEASURED: dict[str, dict] = {
    "amx": {
        "machine": "Intel Xeon with AMX-BF16, 2 cores (issue 23)",
        "speed": "python -m model.bench --no-accuracy, other processes 1.8 % of the CPU: bf16 autocast runs the "
                 "renderer 2.0x (shipped) / 2.7x (paper width) and the visibility map 1.6-1.8x faster than fp32; "
                 "best/paper 1 image + 4 px 679 ms vs the fp32 reference's 1,712 ms; fast's global estimate 34 ms",
        "drift": "not measured on AMX; that of the bf16 kernels of the AVX-512-BF16 CPUs below (bf16 rounds the same "
                 "operands): the largest per mode is kept, the AMD EPYC Zen 5's with the v12 weights on 150 held-out "
                 "v2 photos (local RMSE fast 4.38 %, balanced 9.15 %, best 3.19 %)",
        "bf16_speedup": {"fast": None, "balanced": 2.0, "best": 2.0},
        "drift_max": {"fast": 0.0766, "balanced": 0.0915, "best": 0.0319},
        "modes": {"fast": "fp32", "balanced": "fp32", "best": "fp32"},
        "why": "bf16 is faster (2.0x on the renderer, ~90 % of balanced and best) but its drift is over the 2 % limit "
               "in every mode (the local RMSE: the sun's HDR peaks in the panoramas); URBANLIGHT_PRECISION=bf16 "
               "opts in",
    },
    "amd_avx512_bf16": {
        "machine": "AMD EPYC (Zen 4, family 25 model 17; Zen 5, family 26 model 2), AVX-512 + avx512_bf16, no AMX, "
                   "2 cores",
        "speed": "python -m model.bench --no-paper --both-precisions --threads 1 --cases global,px4, shipped weights, "
                 "on shared machines (interleaved): Zen 4 (v11, other processes 83-89 % of the CPU) bf16 / fp32 "
                 "speed-up 1.07-1.84x; Zen 5 (v12, three runs, other processes 56-69 %) global 0.94-1.99x (fast), "
                 "1.19-1.67x (balanced), 1.18-1.72x (best), 1 image + 4 px 1.21-1.59x, 1.28-1.71x, 1.36-1.54x "
                 "(docs/benchmarks.md)",
        "drift": "relative change of sun E_ang mean / local RMSE, fp32 -> bf16: Zen 4, v11 weights, 40 held-out v1 "
                 "photos: fast 1.09 % / 2.54 %, balanced 0.33 % / 1.36 %, best 0.23 % / 0.14 %; Zen 5, v12 weights, "
                 "40 held-out v2 photos: 7.66 % / 0.20 %, 5.65 % / 2.51 %, 2.69 % / 0.72 %; 150 held-out v2 photos: "
                 "1.84 % / 4.38 %, 1.62 % / 9.15 %, 0.29 % / 3.19 % (on the 150: local log MAE and diffuse "
                 "relighting <= 0.94 %)",
        "bf16_speedup": {"fast": 0.94, "balanced": 1.11, "best": 1.07},
        "drift_max": {"fast": 0.0766, "balanced": 0.0915, "best": 0.0319},
        "modes": {"fast": "fp32", "balanced": "fp32", "best": "fp32"},
        "why": "bf16 is faster in balanced and best, but with the shipped weights on held-out v2 its drift is over the "
               "2 % limit in every mode (the local RMSE: the sun's HDR peaks); URBANLIGHT_PRECISION=bf16 opts in",
    },
    "intel_avx512_bf16": {
        "machine": "Intel Xeon (model 207), 2 cores, AVX-512 + AVX512-BF16, no AMX (README, v4 weights)",
        "speed": "python -m model.bench --threads 1: bf16 autocast 0.61-0.74x the speed of fp32",
        "drift": "see amx (bf16 is slower here, so drift does not decide)",
        "bf16_speedup": {"fast": 0.7, "balanced": 0.7, "best": 0.7},
        "drift_max": {"fast": 0.0289, "balanced": 0.0046, "best": 0.0176},
        "modes": {"fast": "fp32", "balanced": "fp32", "best": "fp32"},
        "why": "bf16 slower than fp32",
    },
    "avx2": {
        "machine": "AMD EPYC, 2 cores, AVX2 only (README)",
        "speed": "python -m model.bench --drift-limit 4: bf16 runs the renderer 59-87x (163x at paper width) and "
                 "the visibility map 31-36x slower than fp32 (no native bf16 kernels)",
        "drift": "not deciding",
        "bf16_speedup": {"fast": 0.02, "balanced": 0.02, "best": 0.02},
        "drift_max": {"fast": 0.0147, "balanced": None, "best": None},
        "modes": {"fast": "fp32", "balanced": "fp32", "best": "fp32"},
        "why": "bf16 20-160x slower than fp32",
    },
}
"""Per device class: the measured figures and, per mode, the precision ``auto`` resolves to. A class (or a mode)
not listed (AVX-512 without avx512_bf16, CUDA: never measured) runs fp32."""


def _env_override() -> str | None:
    v = os.environ.get(PRECISION_ENV, "").strip().lower()
    if not v or v == "auto":
        return None
    if v not in ("fp32", "bf16"):
        raise ValueError(f"{PRECISION_ENV} must be fp32, bf16 or auto, got {v!r}")
    return v


def policy(device: str | torch.device = "cpu") -> dict:
    """What ``auto`` resolves to on this machine, per mode, and why (for ``GET /v1/model`` and the bench)."""
    dev = torch.device(device).type
    cls = "cuda" if dev == "cuda" else cpu_class()
    entry = MEASURED.get(cls) if dev == "cpu" else None
    forced = _env_override()
    modes = {m: (forced or (entry or {}).get("modes", {}).get(m, "fp32")) for m in ("fast", "balanced", "best")}
    return {"device_class": cls, "modes": modes, "forced_by_env": forced,
            "measured_on": (entry or {}).get("machine"), "why": (entry or {}).get("why", "not measured: fp32"),
            "drift_limit": DRIFT_LIMIT, "training": f"fp32 unless a probe finds bf16 >= {TRAIN_BF16_MIN_SPEEDUP}x"}


def base_mode(name: str) -> str:
    """The built-in mode a variant's name derives from ("best+compile" -> "best", "fast@bf16" -> "fast")."""
    return name.split("+", 1)[0].split("@", 1)[0]


def choose_precision(requested: str = "auto", device: str | torch.device = "cpu", mode: str | None = None) -> str:
    """"fp32" or "bf16" for a request. An explicit "fp32" / "bf16" is kept; "auto" is ``URBANLIGHT_PRECISION`` if
    set, else the :data:`MEASURED` choice for ``mode`` on this device class, else fp32 (no mode given, a device
    class or mode never measured). Training's "auto" is decided by :func:`probe_training` instead."""
    if requested not in PRECISIONS:
        raise ValueError(f"precision must be auto, fp32 or bf16, got {requested!r}")
    if requested != "auto":
        return requested
    forced = _env_override()
    if forced:
        return forced
    if mode is None:
        return "fp32"
    return policy(device)["modes"].get(base_mode(mode), "fp32")


def autocast(precision: str, device: str | torch.device = "cpu"):
    """bf16 autocast on ``device``'s type for "bf16"; a disabled (no-op) autocast for "fp32"."""
    dev = torch.device(device).type
    return torch.autocast(dev, dtype=torch.bfloat16, enabled=(precision == "bf16"))


def _to_fp32(x):
    if torch.is_tensor(x) and x.dtype in (torch.bfloat16, torch.float16):
        return x.float()
    if isinstance(x, (list, tuple)) and any(torch.is_tensor(t) for t in x):
        return type(x)(_to_fp32(t) for t in x)
    return x


def exact(fn: Callable) -> Callable:
    """Decorator for SPEC-exact quantities: ``fn`` runs with autocast off (CPU and CUDA) and its bf16 / fp16 tensor
    arguments cast to float32, so its result is float32-exact whatever precision the caller's networks ran in
    (under CPU autocast a matmul, e.g. the weighted mean of the sun cells' directions, would round to bf16)."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        args = tuple(_to_fp32(a) for a in args)
        kwargs = {k: _to_fp32(v) for k, v in kwargs.items()}
        with torch.autocast("cpu", enabled=False):
            if torch.cuda.is_available():
                with torch.autocast("cuda", enabled=False):
                    return fn(*args, **kwargs)
            return fn(*args, **kwargs)

    wrapper.exact = True
    return wrapper


def probe_training(step: Callable[[str], None], pairs: int = 3, device: str | torch.device = "cpu",
                   clock: Callable[[], float] = time.perf_counter) -> dict:
    """Training ``auto``: time ``step(precision)`` (one full training step without the optimizer update) in fp32 and
    bf16, interleaved: one untimed warm-up of each, then ``pairs`` (>= 3) timed pairs whose order alternates
    (fp32 first, then bf16 first, ...), so a machine that slows down slows both alike. bf16 only if the median fp32
    step / the median bf16 step >= TRAIN_BF16_MIN_SPEEDUP. A CPU without bf16 kernels (AVX2: 20-160x slower) is
    not probed.

    Returns {"precision", "fp32_s": [...], "bf16_s": [...], "speedup", "threshold", "pairs", "reason"}.
    """
    if pairs < 3:
        raise ValueError(f"the training precision probe needs at least 3 pairs of steps, got {pairs}")
    out = {"fp32_s": [], "bf16_s": [], "speedup": None, "threshold": TRAIN_BF16_MIN_SPEEDUP, "pairs": pairs,
           "device_class": "cuda" if torch.device(device).type == "cuda" else cpu_class()}
    if torch.device(device).type == "cpu" and not torch.ops.mkldnn._is_mkldnn_bf16_supported():
        return {**out, "precision": "fp32", "reason": "no bf16 kernels on this CPU: not probed"}
    step("fp32")
    step("bf16")
    for i in range(pairs):
        for p in (("fp32", "bf16") if i % 2 == 0 else ("bf16", "fp32")):
            t0 = clock()
            step(p)
            out[f"{p}_s"].append(clock() - t0)
    speedup = statistics.median(out["fp32_s"]) / max(statistics.median(out["bf16_s"]), 1e-12)
    prec = "bf16" if speedup >= TRAIN_BF16_MIN_SPEEDUP else "fp32"
    return {**out, "speedup": speedup, "precision": prec,
            "reason": f"median fp32 step / median bf16 step = {speedup:.2f} "
                      f"({'>=' if prec == 'bf16' else '<'} {TRAIN_BF16_MIN_SPEEDUP})"}
