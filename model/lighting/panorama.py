"""Equirectangular panorama grids of SPEC §2.2 (local 128x64 full sphere, sky dome 128x32 = rows 0..31)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from model.config import DOME_H, PANO_H, PANO_W
from model.lighting.frame import dir_to_elaz, elaz_to_dir

__all__ = ["PANO_W", "PANO_H", "DOME_H", "pixel_elaz", "pano_directions", "solid_angle", "dir_to_pixel",
           "roll_azimuth"]

# PANO_W (128 columns over 360 degrees of azimuth), PANO_H (64 rows, the full sphere) and DOME_H (32: rows 0..31,
# the sky dome) are defined once, in model.config.


def _check_height(height: int) -> None:
    if height not in (PANO_H, DOME_H):
        raise ValueError(f"panorama height must be {PANO_H} (local) or {DOME_H} (dome), got {height}")


def pixel_elaz(height: int = PANO_H, *, device=None, dtype=torch.float32) -> tuple[Tensor, Tensor]:
    """Elevation and azimuth (radians) of every pixel centre.

    Convention:
        - column c: az = (c + 0.5)/128 * 2pi - pi (column 0 behind the camera, centre column ahead)
        - row r: el = pi/2 - (r + 0.5)/64 * pi (row 0 at the top); the dome is rows 0..31 of that grid

    Returns:
        (el, az), each shape (height, 128).
    """
    _check_height(height)
    r = torch.arange(height, device=device, dtype=torch.float64)
    c = torch.arange(PANO_W, device=device, dtype=torch.float64)
    el = math.pi / 2 - (r + 0.5) / PANO_H * math.pi
    az = (c + 0.5) / PANO_W * 2 * math.pi - math.pi
    el, az = torch.meshgrid(el, az, indexing="ij")
    return el.to(dtype), az.to(dtype)


def pano_directions(height: int = PANO_H, *, device=None, dtype=torch.float32) -> Tensor:
    """Unit directions of every pixel centre in the lighting frame, shape (height, 128, 3)."""
    el, az = pixel_elaz(height, device=device, dtype=torch.float64)
    return elaz_to_dir(el, az).to(dtype)


def solid_angle(height: int = PANO_H, *, device=None, dtype=torch.float32) -> Tensor:
    """Solid angle (sr) of each pixel, shape (height, 128).

    Convention:
        Omega(r) = (2pi/128) * (sin el_top(r) - sin el_bottom(r)), el_top(r) = pi/2 - r*pi/64.
        The full 64-row grid sums to 4pi exactly; the dome to 2pi.
    """
    _check_height(height)
    r = torch.arange(height, device=device, dtype=torch.float64)
    top = math.pi / 2 - r * math.pi / PANO_H
    bottom = top - math.pi / PANO_H
    om = (2 * math.pi / PANO_W) * (torch.sin(top) - torch.sin(bottom))
    return om[:, None].expand(height, PANO_W).to(dtype).contiguous()


def dir_to_pixel(d: Tensor, height: int = PANO_H) -> tuple[Tensor, Tensor]:
    """Integer (row, col) of the pixel that contains each direction.

    Convention:
        - pixels are half-open [left, right) x (bottom, top] cells; columns wrap in azimuth: the direction
          straight behind (az = +-pi, the seam) lands in column 0 (or 127 when rounding puts it just below pi)
        - for height 32 (dome), directions below the horizon are clipped to row 31

    Args:
        d: directions, shape (*, 3).

    Returns:
        (row, col) int64 tensors, shape (*).
    """
    _check_height(height)
    el, az = dir_to_elaz(d.to(torch.float64))
    row = torch.floor((math.pi / 2 - el) / math.pi * PANO_H).long().clamp(0, height - 1)
    col = torch.floor((az + math.pi) / (2 * math.pi) * PANO_W).long().remainder(PANO_W)
    return row, col


def roll_azimuth(x: Tensor, k: int) -> Tensor:
    """Rotate panoramas or masks in azimuth by k columns: out[..., j] = x[..., (j - k) mod 128].

    Convention:
        content moves toward higher columns, i.e. every direction's azimuth grows by k * 360/128 degrees.
        A sun at azimuth a in x is at a + k*2.8125 deg in the output.

    Args:
        x: tensor whose last dimension is the 128 columns, shape (*, 128).
        k: number of columns (any integer, negative allowed).
    """
    if x.shape[-1] != PANO_W:
        raise ValueError(f"expected last dimension {PANO_W} (columns), got {tuple(x.shape)}")
    return torch.roll(x, shifts=int(k), dims=-1)
