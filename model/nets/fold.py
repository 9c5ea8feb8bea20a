"""Inference-only rewrite: BatchNorm folded into the convolution before it.

An eval-mode BatchNorm2d is an affine map per channel, ``y = (x - mean) / sqrt(var + eps) * gamma + beta``; after a
Conv2d it folds into that conv's weight and bias exactly (up to float rounding), so the network computes the same
function with one pass over each activation map fewer. The backbone of the shipped preset (EfficientNet-Lite0) has
one BatchNorm after each of its 49 convolutions: on a 2-core AMD EPYC they were ~8 % of the fast mode's global
estimate (``python -m model.bench`` measures the saving).

Only a BatchNorm2d that directly follows a Conv2d in the same ``nn.Sequential`` is folded (the layout of every
conv-BN pair in ``model.nets``); InstanceNorm (per-image statistics) cannot be folded and is left alone.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

__all__ = ["fold_batchnorm", "count_batchnorm"]


def _fused(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> nn.Conv2d:
    out = copy.deepcopy(conv)  # keeps the class (e.g. a "same"-padding subclass) and its forward
    w = conv.weight.detach().float()
    scale = bn.weight.detach().float() / torch.sqrt(bn.running_var.float() + bn.eps) if bn.affine else \
        1.0 / torch.sqrt(bn.running_var.float() + bn.eps)
    shift = (bn.bias.detach().float() if bn.affine else 0.0) - bn.running_mean.float() * scale
    b = conv.bias.detach().float() if conv.bias is not None else torch.zeros_like(scale)
    out.weight = nn.Parameter((w * scale.view(-1, 1, 1, 1)).to(conv.weight.dtype), requires_grad=False)
    out.bias = nn.Parameter((b * scale + shift).to(conv.weight.dtype), requires_grad=False)
    return out


def _foldable(conv: nn.Module, bn: nn.Module) -> bool:
    return (isinstance(conv, nn.Conv2d) and type(bn) is nn.BatchNorm2d and bn.track_running_stats
            and bn.running_mean is not None and bn.num_features == conv.out_channels)


@torch.no_grad()
def fold_batchnorm(module: nn.Module) -> nn.Module:
    """A deep copy of ``module`` in eval mode with every Conv2d → BatchNorm2d pair of a Sequential folded into one
    Conv2d (the BatchNorm replaced by ``nn.Identity``). The original is not touched. For inference only: the copy's
    parameters do not require grad and its former BatchNorms no longer normalise in training mode."""
    out = copy.deepcopy(module).eval()
    for seq in [m for m in out.modules() if isinstance(m, nn.Sequential)]:
        names = list(seq._modules)
        for a, b in zip(names, names[1:]):
            conv, bn = seq._modules[a], seq._modules[b]
            if _foldable(conv, bn):
                seq._modules[a] = _fused(conv, bn)
                seq._modules[b] = nn.Identity()
    out.requires_grad_(False)
    return out


def count_batchnorm(module: nn.Module) -> int:
    """How many BatchNorm layers ``module`` still has."""
    return sum(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in module.modules())
