"""Composition of decoded parts into panoramas (SPEC §1)."""

from __future__ import annotations

import torch
from torch import Tensor

from model.lighting.panorama import DOME_H, PANO_H

__all__ = ["compose_global", "pad_dome", "compose_local"]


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
