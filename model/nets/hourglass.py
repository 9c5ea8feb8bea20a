"""The estimator's local feature extractor: stacked hourglasses, F_global → F_local (reference notes §2.7).

At ``paper`` width: (B, 512, 30, 40) → ConvT ×2 → (B, 256, 60, 80) → two depth-2 hourglasses →
F_local (B, 128, 60, 80). Not built, unlike the original: the two ``conv_last`` blocks (never used)
and the projection-only GroupNorm of every Res. II (never used), 140,800 parameters in all.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from model.config import F_GLOBAL_H, F_GLOBAL_W, EstimatorNetConfig
from model.errors import check_shape
from model.nets.blocks import ConvTNormAct, HourglassResBlock, res_blocks, upsample_bicubic2

__all__ = ["Hourglass", "HourglassStack", "LocalFeatureExtractor", "StackMerge"]


class Hourglass(nn.Module):
    """Hourglass of ``depth`` levels, 3·depth + 1 Res. II blocks (7 at depth 2).

    Per level: ``skip(x) + bicubic2(post(inner(down(avgpool2(x)))))``, where ``inner`` is the next
    level, or one more Res. II at the bottom.

    Shape:
        (B, C, H, W) -> (B, C, H, W), H and W multiples of 2**depth.
    """

    def __init__(self, channels: int, depth: int = 2, device=None, dtype=None) -> None:
        super().__init__()
        if depth < 1:
            raise ValueError(f"hourglass depth must be >= 1, got {depth}")
        dd = {"device": device, "dtype": dtype}
        self.skip = HourglassResBlock(channels, **dd)
        self.down = HourglassResBlock(channels, **dd)
        self.inner = Hourglass(channels, depth - 1, **dd) if depth > 1 else HourglassResBlock(channels, **dd)
        self.post = HourglassResBlock(channels, **dd)

    def forward(self, x: Tensor) -> Tensor:
        low = self.post(self.inner(self.down(F.avg_pool2d(x, 2))))
        return self.skip(x) + upsample_bicubic2(low)


class HourglassStack(nn.Module):
    """One stack: ``top = ResII(HG(x))`` and its output ``l = conv1×1(top)`` (C → C_out, with bias).

    ``forward`` returns ``(top, l)``; the next stack's input is made by :class:`LocalFeatureExtractor`.
    """

    def __init__(self, channels: int, out_channels: int, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        self.hourglass = Hourglass(channels, 2, **dd)
        self.top = HourglassResBlock(channels, **dd)
        self.out = nn.Conv2d(channels, out_channels, 1, **dd)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        top = self.top(self.hourglass(x))
        return top, self.out(top)


class StackMerge(nn.Module):
    """Input of the next stack: ``x + conv1×1(l) + conv1×1(top)`` (both with bias)."""

    def __init__(self, channels: int, out_channels: int, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        self.from_out = nn.Conv2d(out_channels, channels, 1, **dd)
        self.from_top = nn.Conv2d(channels, channels, 1, **dd)

    def forward(self, x: Tensor, top: Tensor, out: Tensor) -> Tensor:
        return x + self.from_out(out) + self.from_top(top)


class LocalFeatureExtractor(nn.Module):
    """F_global (B, C, 30, 40) → F_local (B, C', 60, 80); C = ch(512), C' = ch(128).

    Entry ConvT(k4, s2) + IN + LeakyReLU(0.1), R×1 (IN), then ``cfg.hourglass_stacks`` stacks; only
    the last stack's output is returned (the intermediate one has no loss in the original either).
    Default init (notes §1).
    """

    def __init__(self, cfg: EstimatorNetConfig, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        ch = cfg.channels
        c_in, c_mid, c_out = ch(512), ch(256), ch(128)
        self.in_channels = c_in
        self.out_channels = c_out
        self.entry = ConvTNormAct(c_in, c_mid, **dd)
        self.res = res_blocks(1, c_mid, **dd)
        self.stacks = nn.ModuleList(HourglassStack(c_mid, c_out, **dd) for _ in range(cfg.hourglass_stacks))
        self.merges = nn.ModuleList(StackMerge(c_mid, c_out, **dd) for _ in range(cfg.hourglass_stacks - 1))

    def forward(self, F_global: Tensor) -> Tensor:
        check_shape(F_global, ["B", self.in_channels, F_GLOBAL_H, F_GLOBAL_W], "F_global")
        x = self.res(self.entry(F_global))
        for i, stack in enumerate(self.stacks):
            top, out = stack(x)
            if i < len(self.merges):
                x = self.merges[i](x, top, out)
        return out
