"""HDR log compression of paper Eq. 6 (SPEC §2.5), display tone mapping, radiometric distortion."""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["MU", "T_MAX", "H_MAX", "tonemap", "inverse_tonemap", "display_tonemap", "srgb_encode",
           "srgb_decode", "radiometric_distortion", "sample_distortion", "clip_local"]

MU = 16.0
"""mu of the log mapping."""
T_MAX = 4.5
"""Decoder outputs are clamped to [0, T_MAX] before inversion."""
_LOG1P_MU = math.log1p(MU)
H_MAX = (math.exp(T_MAX * _LOG1P_MU) - 1.0) / MU
"""Radiance at T_MAX (about 2.15e4, in units of the photo's white point)."""
_H_FINITE = torch.finfo(torch.float32).max / MU


def tonemap(H: Tensor, clamp: bool = True) -> Tensor:
    """T = ln(1 + mu H) / ln(1 + mu), the network-space log compression.

    Convention:
        negative inputs and NaN are treated as 0; with ``clamp`` (labels for a loss) H is clipped to H_MAX first;
        without it, values (+inf included) are clipped where mu * H would overflow float32 (T about 31.3).
        Finite and monotone on [0, H_MAX] in float32 and bfloat16 (computed in float32 internally).

    Args:
        H: linear HDR, any shape.
    """
    x = torch.nan_to_num(H.float(), nan=0.0).clamp_min(0.0)
    # unclamped: stop where mu * x would overflow float32 (+inf included), so T stays finite and monotone
    x = x.clamp_max(H_MAX if clamp else _H_FINITE)
    return (torch.log1p(MU * x) / _LOG1P_MU).to(H.dtype if H.is_floating_point() else torch.float32)


def inverse_tonemap(T: Tensor, clamp: bool = True) -> Tensor:
    """H = ((1 + mu)^T - 1)/mu with T clamped to [0, T_MAX] (``clamp=False``: only T >= 0, still finite)."""
    x = torch.nan_to_num(T.float(), nan=0.0, posinf=T_MAX, neginf=0.0).clamp_min(0.0)
    x = x.clamp_max(T_MAX if clamp else 8.0)
    return (torch.expm1(x * _LOG1P_MU) / MU).to(T.dtype if T.is_floating_point() else torch.float32)


def srgb_encode(x: Tensor) -> Tensor:
    """Linear [0,1] -> sRGB-encoded [0,1] (IEC 61966-2-1 curve); input is clipped to [0, 1]."""
    x = torch.nan_to_num(x.float(), nan=0.0).clamp(0.0, 1.0)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(1e-12) ** (1 / 2.4) - 0.055)


def srgb_decode(x: Tensor) -> Tensor:
    """sRGB-encoded [0,1] -> linear [0,1]."""
    x = x.float().clamp(0.0, 1.0)
    return torch.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def display_tonemap(H: Tensor, exposure: float = 1.0) -> Tensor:
    """HDR -> display [0, 1] for PNG previews: Reinhard on exposure*H per channel, then sRGB.

    Finite for any input (NaN -> 0, +inf -> 1).
    """
    x = torch.nan_to_num(H.float() * exposure, nan=0.0, posinf=1e30, neginf=0.0).clamp_min(0.0)
    return srgb_encode(x / (1.0 + x))


def sample_distortion(n: int, generator: torch.Generator | None = None) -> dict[str, Tensor]:
    """Per-image radiometric distortion parameters (SkyNet-style, reference notes §3.5).

    exposure ~ LogNormal(0.2, sqrt 0.2) in [0.1, 10]; white balance ~ N(1, 0.06) in [0.8, 1.2] per channel;
    gamma ~ LogNormal(0.0035, sqrt 0.2) in [0.85, 1.2]. Truncation by rejection sampling.

    Returns:
        {"exposure": (n,), "wb": (n, 3), "gamma": (n,)}.
    """

    def trunc(sample, lo, hi, shape):
        out = sample(shape)
        for _ in range(100):
            bad = (out < lo) | (out > hi)
            if not bad.any():
                break
            out = torch.where(bad, sample(shape), out)
        return out.clamp(lo, hi)

    s = math.sqrt(0.2)
    exp_ = trunc(lambda sh: torch.exp(0.2 + s * torch.randn(sh, generator=generator)), 0.1, 10.0, (n,))
    wb = trunc(lambda sh: 1.0 + 0.06 * torch.randn(sh, generator=generator), 0.8, 1.2, (n, 3))
    gamma = trunc(lambda sh: torch.exp(0.0035 + s * torch.randn(sh, generator=generator)), 0.85, 1.2, (n,))
    return {"exposure": exp_, "wb": wb, "gamma": gamma}


def radiometric_distortion(H: Tensor, params: dict[str, Tensor]) -> Tensor:
    """Apply H' = (H * exposure * wb)^(1/gamma) per image to linear HDR (B, 3, ...); no re-clamp."""
    B = H.shape[0]
    shape = (B, 3) + (1,) * (H.dim() - 2)
    e = params["exposure"].to(H).view(B, *([1] * (H.dim() - 1)))
    wb = params["wb"].to(H).view(shape)
    g = params["gamma"].to(H).view(B, *([1] * (H.dim() - 1)))
    return (H.clamp_min(0.0) * e * wb).pow(1.0 / g)


def clip_local(L: Tensor, S: Tensor, clip: float) -> Tensor:
    """Local panorama with its local-content pixels (S = 1) clipped to ``clip``; visible sky keeps full HDR (the
    label space of the local autoencoder's losses)."""
    return L * (1 - S) + L.clamp_max(clip) * S
