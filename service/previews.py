"""PNG previews: tone-mapped panoramas, a diffuse sphere relit by a panorama, masks.

The sphere is :func:`model.lighting.relight_sphere`'s (direct integration over the panorama, SPEC §2.2 solid
angles, so the sun counts exactly): a white Lambertian sphere seen by the photo's camera shows E/π.
"""

from __future__ import annotations

import io

import numpy as np
import torch
from PIL import Image
from torch import Tensor

from model.lighting import display_tonemap, relight_sphere_image, sphere_normals

__all__ = ["png_bytes", "panorama_png", "sphere_normals", "diffuse_sphere", "sphere_png", "mask_png"]

PREVIEW_EXPOSURE = 1.0
"""Exposure of previews: radiance 1.0 (the photo's white point) maps to display 0.5 before sRGB (Reinhard)."""


def png_bytes(rgb: np.ndarray) -> bytes:
    """PNG of an (H, W), (H, W, 3) or (H, W, 4) uint8 array."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb)).save(buf, format="PNG", optimize=False)
    return buf.getvalue()


def _to_u8(x01: Tensor) -> np.ndarray:
    return (x01.clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).cpu().numpy()


def panorama_png(P: Tensor, exposure: float = PREVIEW_EXPOSURE) -> bytes:
    """Tone-mapped (Reinhard + sRGB) PNG of a (3, H, W) linear HDR panorama."""
    return png_bytes(_to_u8(display_tonemap(P.float(), exposure).permute(1, 2, 0)))


def diffuse_sphere(P: Tensor, size: int = 64, albedo: float = 1.0) -> tuple[Tensor, Tensor]:
    """Radiance of a Lambertian sphere lit by a panorama, seen by the photo's camera
    (:func:`model.lighting.relight_sphere_image`; NaN and infinite radiance count as 0).

    Args:
        P: (3, H, 128) linear HDR panorama (H = 64 full sphere, or 32: a dome, black below the horizon).
        size: image side in pixels.  albedo: diffuse reflectance.

    Returns:
        (radiance (3, size, size) linear on the CPU, 0 outside the disc; inside mask (size, size) bool).
    """
    L = torch.nan_to_num(P.detach().to("cpu", torch.float32), nan=0.0, posinf=0.0).clamp_min(0.0)
    return relight_sphere_image(L, "diffuse", size, albedo)


def sphere_png(P: Tensor, size: int = 64, exposure: float = PREVIEW_EXPOSURE) -> bytes:
    """RGBA PNG of :func:`diffuse_sphere`, transparent outside the disc."""
    L, inside = diffuse_sphere(P, size)
    rgb = _to_u8(display_tonemap(L, exposure).permute(1, 2, 0))
    alpha = inside.cpu().numpy().astype(np.uint8) * 255
    return png_bytes(np.concatenate([rgb, alpha[..., None]], axis=-1))


def mask_png(M: Tensor) -> bytes:
    """8-bit grey PNG of an (H, W) map in [0, 1] (255 = 1)."""
    return png_bytes(_to_u8(torch.nan_to_num(M.float(), nan=0.0)))
