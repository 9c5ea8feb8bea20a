"""The lighting frame of SPEC §2.1: z up, y = camera forward (horizontal), x = camera right."""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["elaz_to_dir", "dir_to_elaz", "wrap_azimuth"]


def elaz_to_dir(el: Tensor, az: Tensor) -> Tensor:
    """Unit direction for elevation/azimuth in the lighting frame (SPEC §2.1).

    Convention:
        - radians; az = 0 ahead (+y), +pi/2 camera right (+x); el = 0 horizon, +pi/2 zenith (+z)
        - d = (cos el sin az, cos el cos az, sin el); any az is accepted (periodic)

    Args:
        el: elevation, shape (*).
        az: azimuth, shape (*), broadcastable with el.

    Returns:
        directions, shape (*, 3), unit length.

    Example:
        >>> elaz_to_dir(torch.tensor(0.0), torch.tensor(0.0))
        tensor([0., 1., 0.])
    """
    el, az = torch.broadcast_tensors(torch.as_tensor(el), torch.as_tensor(az))
    c = torch.cos(el)
    return torch.stack([c * torch.sin(az), c * torch.cos(az), torch.sin(el)], dim=-1)


def dir_to_elaz(d: Tensor) -> tuple[Tensor, Tensor]:
    """Elevation and azimuth (radians) of directions in the lighting frame; inverse of :func:`elaz_to_dir`.

    Convention:
        - d need not be unit length (it is normalised); el in [-pi/2, pi/2], az in (-pi, pi]
        - at the poles az is 0 (atan2(0, 0) = 0)

    Args:
        d: directions, shape (*, 3).

    Returns:
        (el, az), each shape (*).
    """
    d = torch.as_tensor(d)
    if d.shape[-1] != 3:
        raise ValueError(f"expected directions of shape (*, 3), got {tuple(d.shape)}")
    # atan2 of (z, horizontal norm), not asin(z / |d|): asin loses ~sqrt(eps) near the poles in float32
    el = torch.atan2(d[..., 2], torch.hypot(d[..., 0], d[..., 1]))
    az = torch.atan2(d[..., 0], d[..., 1])
    return el, wrap_azimuth(az)


def wrap_azimuth(az: Tensor) -> Tensor:
    """Wrap azimuths (radians) to (-pi, pi].

    Example:
        >>> wrap_azimuth(torch.tensor([-math.pi, 3 * math.pi / 2]))
        tensor([ 3.1416, -1.5708])
    """
    az = torch.as_tensor(az)
    w = torch.remainder(az + math.pi, 2 * math.pi) - math.pi  # [-pi, pi)
    return torch.where(w <= -math.pi, w + 2 * math.pi, w)
