"""Augmentations: radiometric distortion of HDR (stages 1-2) and camera-pipeline perturbations of photos.

The photo perturbation stands in for "another camera pipeline": a tone curve, white balance, sensor noise, a slight
blur, JPEG compression and 8-bit re-quantisation, applied to the sRGB photo with one distribution for every sky
condition. Training leaves the photo's exposure alone (``exposure=0``): the labels are relative to it (SPEC §2.5)
and code labels cannot be rescaled, so exposure varies only at render time, where the labels follow it. The
evaluation's ``--camera-shift`` uses the same family with a fixed seed and an exposure jitter, so robustness to it
is measured, not assumed.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from model.lighting.tonemap import radiometric_distortion, sample_distortion, srgb_decode, srgb_encode

__all__ = ["maybe_distort", "camera_shift", "jpeg", "unseen_camera", "rotate_dir_z", "TRAIN_JPEG_QUALITY",
           "UNSEEN_JPEG_QUALITY"]


def maybe_distort(H_list: list[Tensor], p: float, g: torch.Generator) -> list[Tensor]:
    """With probability p (one coin per batch), apply the same per-image distortion to each tensor in H_list."""
    if p <= 0 or torch.rand((), generator=g).item() >= p:
        return H_list
    params = sample_distortion(H_list[0].shape[0], generator=g)
    return [radiometric_distortion(H, params) for H in H_list]


UNSEEN_JPEG_QUALITY = (30, 70)


def unseen_camera(image: Tensor, g: torch.Generator) -> Tensor:
    """Photos (B, 3, H, W) in [0, 1] through a camera pipeline that training never uses: a Reinhard-style tone
    remap of the linear photo, signal-dependent (shot + read) noise, and JPEG at quality 30-70. For checking that
    the lighting estimate does not move with how the photo was taken."""
    B = image.shape[0]
    dev = image.device
    lin = srgb_decode(image.clamp(0, 1))
    w = 0.5 + torch.rand(B, 1, 1, 1, generator=g).to(dev)  # the white point of the remap, 0.5-1.5
    lin = lin * (1 + lin / (w * w)) / (1 + lin)  # Reinhard extended: compresses highlights, lifts nothing
    lin = lin / lin.amax(dim=(1, 2, 3), keepdim=True).clamp_min(1e-6) * image.amax(dim=(1, 2, 3), keepdim=True)
    shot = (0.002 + 0.006 * torch.rand(B, 1, 1, 1, generator=g)).to(dev)
    sigma = torch.sqrt(shot * lin.clamp_min(0) + 1e-5)
    lin = (lin + sigma * torch.randn(lin.shape, generator=g).to(dev)).clamp(0, 1)
    out = torch.round(srgb_encode(lin) * 255) / 255
    q = int(torch.randint(UNSEEN_JPEG_QUALITY[0], UNSEEN_JPEG_QUALITY[1] + 1, (), generator=g))
    return jpeg(out.to(image.dtype), q)


def rotate_dir_z(d: Tensor, angle: float | Tensor) -> Tensor:
    """Rotate directions (B, 3) about z so that their azimuth grows by ``angle`` radians (SPEC §2.1 frame)."""
    a = torch.as_tensor(angle, dtype=d.dtype, device=d.device)
    c, s = torch.cos(a), torch.sin(a)
    # az measured from +y toward +x: x = cos(el) sin(az), y = cos(el) cos(az)
    x = d[..., 0] * c + d[..., 1] * s
    y = -d[..., 0] * s + d[..., 1] * c
    return torch.stack([x, y, d[..., 2]], dim=-1)


TRAIN_JPEG_QUALITY = (75, 95)
"""JPEG qualities drawn by training's camera pipeline (the robustness check uses 30-70, which training never sees)."""


def jpeg(image: Tensor, quality: int) -> Tensor:
    """Photos (B, 3, H, W) in [0, 1] through a JPEG encode/decode at ``quality`` (PIL, 4:2:0)."""
    import io

    import numpy as np
    from PIL import Image

    out = []
    for im in image:
        a = (im.detach().float().clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255 + 0.5).astype(np.uint8)
        buf = io.BytesIO()
        Image.fromarray(a).save(buf, format="JPEG", quality=int(quality))
        buf.seek(0)
        b = np.asarray(Image.open(buf).convert("RGB"), np.float32) / 255
        out.append(torch.from_numpy(b).permute(2, 0, 1))
    return torch.stack(out).to(device=image.device, dtype=image.dtype)


def camera_shift(image: Tensor, g: torch.Generator, strength: float = 1.0, exposure: float = 0.5,
                 jpeg_quality: tuple[int, int] | None = None) -> Tensor:
    """Perturb photos (B, 3, H, W) in [0, 1] as another camera pipeline would; output in [0, 1].

    ``exposure``: half-width of the exposure jitter in natural-log units (0 in training, see the module docstring);
    ``jpeg_quality``: (lo, hi) JPEG qualities drawn per batch, None for no JPEG (e.g. :data:`TRAIN_JPEG_QUALITY`)."""
    B = image.shape[0]
    dev = image.device

    def u(lo, hi, *shape):
        return (lo + (hi - lo) * torch.rand(*shape, generator=g)).to(dev)

    lin = srgb_decode(image)
    lin = lin * torch.exp(u(-1.0, 1.0, B, 1, 1, 1) * exposure * strength)  # exposure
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
    out = (torch.round(out.clamp(0, 1) * 255) / 255).to(image.dtype)
    if jpeg_quality is not None:
        q = int(torch.randint(int(jpeg_quality[0]), int(jpeg_quality[1]) + 1, (), generator=g))
        out = jpeg(out, q)
    return out
