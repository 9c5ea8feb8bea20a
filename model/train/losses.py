"""Loss terms as pure tensor functions (nerfstudio style); stages weight them into a dict that is logged as is."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from model.lighting.panorama import solid_angle

__all__ = ["masked_l1", "masked_l2", "sun_energy", "log_energy_loss", "code_l2", "sun_position_ce"]


def masked_l1(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    """mean |pred*mask - target*mask| over all elements (the original's reduction='mean' on masked tensors)."""
    if mask is None:
        return (pred - target).abs().mean()
    return ((pred - target) * mask).abs().mean()


def masked_l2(pred: Tensor, target: Tensor, mask: Tensor | None = None) -> Tensor:
    if mask is None:
        return ((pred - target) ** 2).mean()
    return (((pred - target) * mask) ** 2).mean()


def sun_energy(P: Tensor, M_sun: Tensor, background: Tensor | None = None) -> Tensor:
    """Integrated energy inside the sun mask, sum of (P - background)+ * Omega over the dome: (B, 3, 32, 128) -> (B, 3)."""
    om = solid_angle(P.shape[-2], device=P.device, dtype=P.dtype)
    x = P if background is None else (P - background).clamp_min(0.0)
    return (x * M_sun * om).sum(dim=(-2, -1))


def log_energy_loss(E_pred: Tensor, E_true: Tensor, weight: Tensor) -> Tensor:
    """Mean over weighted items of |log(1+E_pred) - log(1+E_true)| (per channel). weight: (B,) in {0, 1}."""
    d = (torch.log1p(E_pred.clamp_min(0)) - torch.log1p(E_true.clamp_min(0))).abs().mean(-1)
    return (d * weight).sum() / weight.sum().clamp_min(1.0)


def code_l2(pred: Tensor, target: Tensor, weight: Tensor | None = None) -> Tensor:
    """mean squared error of codes (B, C) or (B, N, C); optional per-item weight (B,)."""
    d = ((pred - target) ** 2).flatten(1).mean(1)
    if weight is None:
        return d.mean()
    return (d * weight).sum() / weight.sum().clamp_min(1.0)


def sun_position_ce(logits: Tensor, target: Tensor) -> Tensor:
    """Softmax cross-entropy over the 257 classes (256 cells + no sun)."""
    return F.cross_entropy(logits.float(), target)
