"""PNG previews: tone-mapped panoramas, a diffuse sphere relit by a panorama, masks.

The sphere is lit by direct integration over the panorama (SPEC §2.2 solid angles), so the sun counts exactly:
E(n) = Σ_d L(d) max(0, n·d) Ω(d); a white Lambertian sphere shows E/π.
It is seen by the photo's camera (looking along +y, x to the right, z up): image column -> +x, image row -> −z,
so the visible hemisphere has normals n = (u, −sqrt(1 − u² − v²), −v).
"""

from __future__ import annotations

import functools
import io

import numpy as np
import torch
from PIL import Image
from torch import Tensor

from model.lighting.panorama import pano_directions, solid_angle
from model.lighting.tonemap import display_tonemap

__all__ = ["png_bytes", "panorama_png", "sphere_normals", "panorama_lights", "diffuse_sphere", "sphere_png", "mask_png"]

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


@functools.lru_cache(maxsize=4)
def _grid(H: int) -> tuple[Tensor, Tensor]:
    """Cached (directions (H, W, 3), solid angles (H, W)) in float64 on the CPU."""
    return pano_directions(H, dtype=torch.float64), solid_angle(H, dtype=torch.float64)


@functools.lru_cache(maxsize=4)
def sphere_normals(size: int = 64) -> tuple[Tensor, Tensor]:
    """Normals of the camera-facing hemisphere of a sphere filling a size×size image, lighting frame.

    Returns:
        (normals (size, size, 3) unit, zero outside the disc; inside (size, size) bool). Cached: do not modify.
    """
    c = (torch.arange(size, dtype=torch.float32) + 0.5) / size * 2 - 1
    v, u = torch.meshgrid(c, c, indexing="ij")  # v: image down, u: image right
    r2 = u * u + v * v
    inside = r2 < 1.0
    n = torch.stack([u, -torch.sqrt((1 - r2).clamp_min(0)), -v], dim=-1)
    return n * inside[..., None], inside


def panorama_lights(P: Tensor, block: int = 4) -> tuple[Tensor, Tensor]:
    """Compress a panorama into one directional light per block x block pixels, preserving energy.

    Each light carries the block's Σ L Ω per channel (irradiance at normal incidence) and points along the
    luminance-weighted mean direction of the block, so a sun keeps its exact direction.

    Args:
        P: (3, H, 128) linear HDR, H = 64 or 32.  block: side of a block (divides H and 128).

    Returns:
        (directions (K, 3) unit, energy (K, 3)), K = H*128/block^2.
    """
    H, W = P.shape[-2:]
    d, om = _grid(H)  # (H, W, 3), (H, W)
    L = torch.nan_to_num(P.detach().to("cpu", torch.float64), nan=0.0, posinf=0.0).clamp_min(0.0)
    E = L * om  # (3, H, W)
    lum = (0.2126 * E[0] + 0.7152 * E[1] + 0.0722 * E[2]) + 1e-9 * om  # tiny floor: empty blocks use geometry

    def blocks(x: Tensor) -> Tensor:  # (..., H, W) -> (..., H/b * W/b) sums
        return x.reshape(*x.shape[:-2], H // block, block, W // block, block).sum(dim=(-3, -1)).flatten(-2)

    dirs = blocks((d * lum[..., None]).permute(2, 0, 1)).T  # (K, 3)
    dirs = dirs / torch.linalg.vector_norm(dirs, dim=-1, keepdim=True).clamp_min(1e-30)
    return dirs.float(), blocks(E).T.float()


def diffuse_sphere(P: Tensor, size: int = 64, albedo: float = 1.0) -> tuple[Tensor, Tensor]:
    """Radiance of a Lambertian sphere lit by a panorama, seen by the photo's camera.

    E(n) = Σ_lights E_k max(0, n·d_k) over :func:`panorama_lights` (4x4-pixel blocks, energy-preserving; the
    cosine lobe is so smooth that this is within ~1% of the per-pixel sum), radiance = albedo E / π.

    Args:
        P: (3, H, 128) linear HDR panorama (H = 64 full sphere, or 32: a dome, black below the horizon).
        size: image side in pixels.  albedo: diffuse reflectance.

    Returns:
        (radiance (3, size, size) linear on the CPU, 0 outside the disc; inside mask (size, size) bool).
    """
    dirs, E_k = panorama_lights(P)
    n, inside = sphere_normals(size)
    E = (n.reshape(-1, 3) @ dirs.T).clamp_min(0.0) @ E_k  # (S*S, 3)
    L = (albedo / torch.pi) * E.T.reshape(3, size, size)
    return L * inside, inside


def sphere_png(P: Tensor, size: int = 64, exposure: float = PREVIEW_EXPOSURE) -> bytes:
    """RGBA PNG of :func:`diffuse_sphere`, transparent outside the disc."""
    L, inside = diffuse_sphere(P, size)
    rgb = _to_u8(display_tonemap(L, exposure).permute(1, 2, 0))
    alpha = inside.cpu().numpy().astype(np.uint8) * 255
    return png_bytes(np.concatenate([rgb, alpha[..., None]], axis=-1))


def mask_png(M: Tensor) -> bytes:
    """8-bit grey PNG of an (H, W) map in [0, 1] (255 = 1)."""
    return png_bytes(_to_u8(torch.nan_to_num(M.float(), nan=0.0)))
