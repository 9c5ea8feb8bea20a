"""Turning tensors into JSON-safe values: finite float lists, base64 EXR/PNG, content negotiation."""

from __future__ import annotations

import base64
import json
import math

import numpy as np
import torch
from torch import Tensor

from model.exr import HALF_MAX, exr_bytes

__all__ = ["EXR_MEDIA_TYPE", "F32_MAX", "EXCERPT_CHARS", "excerpt", "finite", "floats", "b64", "exr_of", "wants_exr",
           "json_safe"]

EXR_MEDIA_TYPE = "image/x-exr"
F32_MAX = float(np.finfo(np.float32).max)
EXCERPT_CHARS = 40
"""Most characters of a refused value quoted back in an error message."""


def excerpt(value, limit: int = EXCERPT_CHARS) -> str:
    """A refused value as error messages quote it: as JSON, ASCII-escaped, at most ``limit`` characters of it.

    Example:
        >>> excerpt("x" * 100, 5)
        '"xxxxx"... (100 characters)'
    """
    if not isinstance(value, str):  # a JSON value (number, boolean, list, ...) is quoted as JSON
        try:
            text = json.dumps(value, ensure_ascii=True, allow_nan=True, default=str)
        except (ValueError, RecursionError):
            text = "(a value)"
        return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"
    quoted = json.dumps(value[:limit], ensure_ascii=True)
    return quoted if len(value) <= limit else f"{quoted}... ({len(value)} characters)"



def finite(v: float) -> float:
    """A finite float: NaN -> 0, ±inf -> ±float32 max."""
    v = float(v)
    if math.isfinite(v):
        return v
    return 0.0 if math.isnan(v) else math.copysign(F32_MAX, v)


def floats(t: Tensor) -> list:
    """Nested lists of finite floats from a tensor (NaN -> 0, ±inf -> ±float32 max)."""
    return torch.nan_to_num(t.detach().to("cpu", torch.float64), nan=0.0, posinf=F32_MAX, neginf=-F32_MAX).tolist()


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def exr_of(P: Tensor, half: bool = False) -> bytes:
    """EXR file bytes of one (3, H, W) linear panorama: float32 (exact) or float16 clamped to ±65504."""
    rgb = torch.nan_to_num(P.detach().to("cpu", torch.float32), nan=0.0, posinf=F32_MAX, neginf=-F32_MAX)
    if half:
        rgb = rgb.clamp(-HALF_MAX, HALF_MAX)
    return exr_bytes(rgb.permute(1, 2, 0).numpy(), half=half)


def exr_response(P: Tensor, kind: str, half: bool = False):
    """The EXR file of one panorama as an HTTP response (``Accept: image/x-exr``); kind: "local" or "sky_dome"."""
    from fastapi.responses import Response

    return Response(exr_of(P, half=half), media_type=EXR_MEDIA_TYPE,
                    headers={"Content-Disposition": f'attachment; filename="{kind}.exr"', "X-Urbanlight-Panorama": kind})


def wants_exr(accept: str | None) -> bool:
    """Whether an Accept header prefers image/x-exr over JSON (by q value, ties to the one listed first)."""
    if not accept:
        return False
    best: dict[str, tuple[float, int]] = {}
    for i, part in enumerate(accept.split(",")):
        fields = [f.strip() for f in part.split(";")]
        mt = fields[0].lower()
        q = 1.0
        for f in fields[1:]:
            if f.lower().startswith("q="):
                try:
                    q = float(f[2:])
                except ValueError:
                    q = 0.0
        if mt in (EXR_MEDIA_TYPE, "application/json") and q > 0 and (mt not in best or q > best[mt][0]):
            best[mt] = (q, i)
    if EXR_MEDIA_TYPE not in best:
        return False
    if "application/json" not in best:
        return True
    qe, ie = best[EXR_MEDIA_TYPE]
    qj, ij = best["application/json"]
    return qe > qj or (qe == qj and ie < ij)


def json_safe(obj):
    """A copy of plain data with every non-finite float replaced (see :func:`finite`) and tensors as lists."""
    if isinstance(obj, float):
        return finite(obj)
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, Tensor):
        return floats(obj) if obj.is_floating_point() else obj.tolist()
    if obj is None or isinstance(obj, (str, int, bool)):
        return obj
    return str(obj)
