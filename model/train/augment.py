"""Augmentations: radiometric distortion of HDR (stages 1-2) and camera-pipeline perturbations of photos.

The photo perturbation stands in for "another camera pipeline": a tone curve, white balance, exposure, sensor
noise, a slight blur and 8-bit re-quantisation, applied to the sRGB photo. The evaluation's ``--camera-shift``
uses the same family with a fixed seed, so robustness to it is measured, not assumed.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from model.lighting.tonemap import radiometric_distortion, sample_distortion, srgb_decode, srgb_encode

__all__ = ["maybe_distort", "camera_shift", "rotate_dir_z"]


def maybe_distort(H_list: list[Tensor], p: float, g: torch.Generator) -> list[Tensor]:
    """With probability p (one coin per batch), apply the same per-image distortion to each tensor in H_list."""
    if p <= 0 or torch.rand((), generator=g).item() >= p:
        return H_list
    params = sample_distortion(H_list[0].shape[0], generator=g)
    return [radiometric_distortion(H, params) for H in H_list]


def rotate_dir_z(d: Tensor, angle: float | Tensor) -> Tensor:
    """Rotate directions (B, 3) about z so that their azimuth grows by ``angle`` radians (SPEC §2.1 frame)."""
    a = torch.as_tensor(angle, dtype=d.dtype, device=d.device)
    c, s = torch.cos(a), torch.sin(a)
    # az measured from +y toward +x: x = cos(el) sin(az), y = cos(el) cos(az)
    x = d[..., 0] * c + d[..., 1] * s
    y = -d[..., 0] * s + d[..., 1] * c
    return torch.stack([x, y, d[..., 2]], dim=-1)


def camera_shift(image: Tensor, g: torch.Generator, strength: float = 1.0) -> Tensor:
    """Perturb photos (B, 3, H, W) in [0, 1] as another camera pipeline would; output in [0, 1]."""
    B = image.shape[0]
    dev = image.device

    def u(lo, hi, *shape):
        return (lo + (hi - lo) * torch.rand(*shape, generator=g)).to(dev)

    lin = srgb_decode(image)
    lin = lin * torch.exp(u(-0.5, 0.5, B, 1, 1, 1) * strength)  # exposure
    lin = lin * torch.exp(u(-0.12, 0.12, B, 3, 1, 1) * strength)  # white balance
    lin = lin.clamp(0, 1)
    gamma = torch.exp(u(-0.25, 0.25, B, 1, 1, 1) * strength)  # tone-curve shape
    out = srgb_encode(lin) ** gamma
    contrast = 1.0 + u(-0.2, 0.2, B, 1, 1, 1) * strength  # S-curve-ish contrast around mid grey
    out = (out - 0.5) * contrast + 0.5
    if torch.rand((), generator=g).item() < 0.5:  # slight optical blur
        k = torch.tensor([0.25, 0.5, 0.25], device=dev)
        k2 = (k[:, None] * k[None, :])[None, None].repeat(3, 1, 1, 1)
        out = F.conv2d(F.pad(out, (1, 1, 1, 1), mode="replicate"), k2, groups=3)
    noise = u(0.0, 0.02, B, 1, 1, 1) * strength
    out = out + noise * torch.randn(out.shape, generator=g).to(dev)
    return (torch.round(out.clamp(0, 1) * 255) / 255).to(image.dtype)
