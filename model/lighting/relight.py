"""Relighting: a diffuse or glossy sphere lit by a panorama, by direct integration over its pixels.

The sphere is an orthographic S x S view along camera-forward (+y) of a unit sphere: pixel (row i, col j) centre
-> u = (j + 0.5)/S * 2 - 1 (image right = +x), w = 1 - (i + 0.5)/S * 2 (image up = +z), inside where
u^2 + w^2 < 1, normal n = (u, -sqrt(1 - u^2 - w^2), w) facing the viewer at -y.

- Diffuse: ``albedo/pi * sum_w L(w) max(0, n.w) Omega(w)`` (SPEC §2.2 solid angles, so a sun counts exactly).
- Glossy: a normalised Phong lobe around the mirror direction r of the view vector,
  ``(s+1)/(2 pi) * sum_w L(w) max(0, r.w)^s [n.w > 0] Omega(w)`` (reflectance 1).

A constant environment c renders c * albedo (diffuse) and c (glossy, where the lobe is above the surface). The
evaluation's relighting errors (:mod:`model.eval.metrics`) and the service's sphere previews both render with
:func:`relight_sphere`.
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch
from torch import Tensor

from model.lighting.panorama import PANO_W, pano_directions, solid_angle

__all__ = ["SPHERE_KINDS", "sphere_normals", "relight_sphere", "relight_sphere_image"]

SPHERE_KINDS = ("diffuse", "glossy")


@lru_cache(maxsize=8)
def sphere_normals(size: int = 64) -> tuple[Tensor, Tensor]:
    """(normals (size, size, 3) float32, zero outside the disc; inside (size, size) bool). Cached: do not modify."""
    c = (torch.arange(size, dtype=torch.float64) + 0.5) / size * 2 - 1
    w, u = torch.meshgrid(-c, c, indexing="ij")
    r2 = u * u + w * w
    inside = r2 < 1.0
    n = torch.stack([u, -torch.sqrt((1 - r2).clamp_min(0.0)), w], dim=-1) * inside[..., None]
    return n.float(), inside


@lru_cache(maxsize=8)
def _weights(kind: str, size: int, height: int, exponent: float) -> tuple[Tensor, Tensor]:
    """(height*128, Np) float32 weights from a flattened panorama to the Np sphere pixels, and the disc mask."""
    n, inside = sphere_normals(size)
    n = n[inside]  # (Np, 3)
    d = pano_directions(height).reshape(-1, 3)  # (K, 3)
    om = solid_angle(height).reshape(-1, 1)
    ndw = d @ n.T  # (K, Np)
    if kind == "diffuse":
        Wt = ndw.clamp_min(0.0) * (om / math.pi)
    elif kind == "glossy":
        v = torch.tensor([0.0, -1.0, 0.0])
        r = 2 * (n @ v)[:, None] * n - v  # mirror of the view vector
        Wt = (d @ r.T).clamp_min(0.0).pow(exponent) * (ndw > 0) * (om * (exponent + 1) / (2 * math.pi))
    else:
        raise ValueError(f"sphere kind must be one of {SPHERE_KINDS}, got {kind!r}")
    return Wt.contiguous(), inside


def relight_sphere(P: Tensor, kind: str = "diffuse", size: int = 64, albedo: float = 1.0,
                   exponent: float = 32.0) -> tuple[Tensor, Tensor]:
    """A diffuse (``albedo``) or glossy (Phong ``exponent``) sphere lit by panoramas.

    Args:
        P: (B, 3, H, 128) linear HDR on the SPEC §2.2 grid (H = 64 full sphere, or 32: a dome, black below).

    Returns:
        (values (B, 3, Np) linear HDR of the Np pixels inside the disc, on P's device; inside (size, size) bool).
    """
    if P.dim() != 4 or P.shape[1] != 3 or P.shape[-1] != PANO_W:
        raise ValueError(f"expected panoramas (B, 3, H, {PANO_W}), got {tuple(P.shape)}")
    Wt, inside = _weights(kind, int(size), int(P.shape[-2]), float(exponent))
    out = P.float().flatten(2) @ Wt.to(P.device)  # (B, 3, K) @ (K, Np)
    if kind == "diffuse" and albedo != 1.0:
        out = out * albedo
    return out, inside


def relight_sphere_image(P: Tensor, kind: str = "diffuse", size: int = 64, albedo: float = 1.0,
                         exponent: float = 32.0) -> tuple[Tensor, Tensor]:
    """:func:`relight_sphere` of one (3, H, 128) panorama as an image: ((3, size, size), 0 outside; inside)."""
    vals, inside = relight_sphere(P[None], kind, size, albedo, exponent)
    img = vals.new_zeros(3, size, size)
    img[:, inside.to(vals.device)] = vals[0]
    return img, inside
