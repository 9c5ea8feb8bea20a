"""Composition of decoded parts into panoramas (SPEC §1)."""

from __future__ import annotations

import torch
from torch import Tensor

from model.lighting.panorama import DOME_H, PANO_H

__all__ = ["compose_global", "pad_dome", "compose_local", "weigh_sun", "compose_local_sun"]


def compose_global(P_sky: Tensor, P_sun: Tensor, M_sun: Tensor) -> Tensor:
    """P_global = P_sky * (1 - M_sun) + P_sun, all (B, *, 32, 128) linear HDR."""
    return P_sky * (1.0 - M_sun) + P_sun


def pad_dome(P_global: Tensor) -> Tensor:
    """Dome (B, C, 32, 128) -> full sphere (B, C, 64, 128) with zeros below the horizon."""
    if P_global.shape[-2] != DOME_H:
        raise ValueError(f"expected a dome of height {DOME_H}, got {tuple(P_global.shape)}")
    pad = torch.zeros(*P_global.shape[:-2], PANO_H - DOME_H, P_global.shape[-1], dtype=P_global.dtype,
                      device=P_global.device)
    return torch.cat([P_global, pad], dim=-2)


def compose_local(P_global: Tensor, P_app: Tensor, M_sil: Tensor) -> Tensor:
    """P_local = pad(P_global) * (1 - M_sil) + P_app * M_sil.

    Args:
        P_global: (B, 3, 32, 128) or already padded (B, 3, 64, 128).
        P_app: (B, 3, 64, 128).  M_sil: (B, 1, 64, 128) in [0, 1], 1 = local geometry.
    """
    if P_global.shape[-2] == DOME_H:
        P_global = pad_dome(P_global)
    return P_global * (1.0 - M_sil) + P_app * M_sil


def weigh_sun(P_global: Tensor, P_sky: Tensor, weight: Tensor | None) -> Tensor:
    """The dome a point sees, with its direct sun scaled by ``weight``: ``P_sky + w (P_global - P_sky)``.

    The sun in a probe's panorama is its energy times the sun's visibility from the probe (SPEC §2.5): w = 1 keeps
    the whole sun (lit), w = 0 leaves the sky decoder's dome with no sun patch cut out (shadowed), and a fraction
    keeps that part of it (a point the visibility head is unsure of: the expected sun, like a penumbra).

    Args:
        P_global, P_sky: (N, 3, 32, 128) or batch 1.  weight: (N,) bool or float in [0, 1]; None keeps the sun.
    """
    if weight is None:
        return P_global
    w = weight.to(P_global.device, P_global.dtype).clamp(0.0, 1.0).view(-1, *([1] * (P_global.dim() - 1)))
    # exact at the ends (w = 1 is P_global itself, not P_sky + (P_global - P_sky) with its rounding)
    return torch.where(w >= 1.0, P_global, torch.where(w <= 0.0, P_sky, P_sky + w * (P_global - P_sky)))


def compose_local_sun(P_sky: Tensor, P_sun: Tensor, P_app: Tensor, M_sil: Tensor, weight: Tensor | None) -> Tensor:
    """A point's local panorama with its direct sun following its verdict (SPEC §2.3):
    ``pad(P_sky) (1 - M_sil) + P_app M_sil + w pad(P_sun)``.

    The sun ``P_sun`` (the dome's sun layer, e.g. the sub-pixel splat) is added on top of the composition, weighted by
    the point's sun weight ``w`` and *not* by ``1 - M_sil``: the verdict decides whether the point sees the sun,
    not the silhouette. So the panorama's sun energy ``sum (P - P0) Omega`` (P0 = the same composition with w = 0)
    is exactly ``w`` times the dome's.

    Args:
        P_sky, P_sun: (N, 3, 32, 128) (or already padded to 64 rows), batch N or 1.  P_app: (N, 3, 64, 128).
        M_sil: (N, 1, 64, 128) in [0, 1].  weight: (N,) bool or float, clamped to [0, 1]; None = 1 (the whole sun).
    """
    pad = lambda t: pad_dome(t) if t.shape[-2] == DOME_H else t  # noqa: E731
    P = compose_local(pad(P_sky), P_app, M_sil)
    S = pad(P_sun).to(P.dtype)
    if weight is None:
        return P + S
    w = weight.to(P.device, P.dtype).clamp(0.0, 1.0).view(-1, *([1] * (P.dim() - 1)))
    return P + w * S
