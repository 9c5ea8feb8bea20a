"""Building blocks shared by all networks (reference notes §1).

Every convolution pads with zeros ("same" padding for odd kernels, 1 for the k=4/s=2 down-sampling).
``InstanceNorm2d`` is PyTorch's default (no affine, no running stats), so train and eval behave alike;
``GroupNorm`` uses ``gcd(32, C)`` groups so that every width builds (SPEC §6).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "ConvNormAct",
    "ConvTNormAct",
    "HourglassResBlock",
    "ResBlock",
    "UpConv",
    "UpConvNormAct",
    "act_layer",
    "kaiming_init_",
    "norm_layer",
    "res_blocks",
    "tile_code",
    "upsample_bicubic2",
]

LEAKY_SLOPE = 0.1
"""Negative slope of every LeakyReLU used by the released models."""


def norm_layer(kind: str, channels: int, device=None, dtype=None) -> nn.Module:
    """``"in"`` InstanceNorm2d (no affine), ``"gn"`` GroupNorm(gcd(32, C), C) (affine), ``"none"`` identity."""
    if kind == "in":
        return nn.InstanceNorm2d(channels)
    if kind == "gn":
        return nn.GroupNorm(math.gcd(32, channels), channels, device=device, dtype=dtype)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"norm must be 'in', 'gn' or 'none', got {kind!r}")


def act_layer(kind: str) -> nn.Module:
    """``"relu"``, ``"lrelu"`` (LeakyReLU(0.1)) or ``"none"``."""
    if kind == "relu":
        return nn.ReLU(inplace=True)
    if kind == "lrelu":
        return nn.LeakyReLU(LEAKY_SLOPE, inplace=True)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"act must be 'relu', 'lrelu' or 'none', got {kind!r}")


class ConvNormAct(nn.Sequential):
    """Zero-padded Conv2d (with bias by default), then norm, then activation (the notes' ``C(k, ci→co)``).

    Shape:
        (B, in_ch, H, W) -> (B, out_ch, H/stride, W/stride)
    """

    def __init__(
        self,
        in_ch: int,
        out_ch: int,
        kernel_size: int,
        stride: int = 1,
        norm: str = "in",
        act: str = "relu",
        bias: bool = True,
        device=None,
        dtype=None,
    ) -> None:
        padding = kernel_size // 2 if kernel_size % 2 else (kernel_size - stride) // 2
        super().__init__()
        self.conv = nn.Conv2d(in_ch, out_ch, kernel_size, stride, padding, bias=bias, device=device, dtype=dtype)
        self.norm = norm_layer(norm, out_ch, device=device, dtype=dtype)
        self.act = act_layer(act)


class ResBlock(nn.Module):
    """Res. I (MUNIT style): ``x + C(3, no act)(C(3)(x))``, no activation after the sum.

    Shape:
        (B, dim, H, W) -> (B, dim, H, W)
    """

    def __init__(self, dim: int, norm: str = "in", act: str = "relu", device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        self.conv1 = ConvNormAct(dim, dim, 3, norm=norm, act=act, **dd)
        self.conv2 = ConvNormAct(dim, dim, 3, norm=norm, act="none", **dd)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(self.conv1(x))


def res_blocks(n: int, dim: int, norm: str = "in", device=None, dtype=None) -> nn.Sequential:
    """``n`` Res. I in sequence (the notes' ``R×n(dim)``); ``n = 0`` is the identity."""
    return nn.Sequential(*(ResBlock(dim, norm=norm, device=device, dtype=dtype) for _ in range(n)))


class HourglassResBlock(nn.Module):
    """Res. II: pre-activation bottleneck of the hourglass, ``concat(b1, b2, b3) + x``.

    ``b1 = conv3(ReLU(GN(x)))`` with C/2 channels, ``b2`` from b1 with C/4, ``b3`` from b2 with the rest
    (C/4 when C is a multiple of 4). Convolutions have no bias; GN has gcd(32, ·) groups. The
    original's fourth GN (projection shortcut only, never used) is not built.

    Shape:
        (B, C, H, W) -> (B, C, H, W)
    """

    def __init__(self, channels: int, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        c1 = channels // 2
        c2 = channels // 4
        c3 = channels - c1 - c2
        self.norm1 = norm_layer("gn", channels, **dd)
        self.conv1 = nn.Conv2d(channels, c1, 3, 1, 1, bias=False, **dd)
        self.norm2 = norm_layer("gn", c1, **dd)
        self.conv2 = nn.Conv2d(c1, c2, 3, 1, 1, bias=False, **dd)
        self.norm3 = norm_layer("gn", c2, **dd)
        self.conv3 = nn.Conv2d(c2, c3, 3, 1, 1, bias=False, **dd)

    def forward(self, x: Tensor) -> Tensor:
        b1 = self.conv1(F.relu(self.norm1(x)))
        b2 = self.conv2(F.relu(self.norm2(b1)))
        b3 = self.conv3(F.relu(self.norm3(b2)))
        return torch.cat([b1, b2, b3], dim=1) + x


class UpConv(nn.Sequential):
    """D_sky / R_app "Deconv k3 s1": bilinear ×2 (align_corners=False) → Conv3×3 no bias → LeakyReLU(0.1).

    No norm. Shape: (B, in_ch, H, W) -> (B, out_ch, 2H, 2W)
    """

    def __init__(self, in_ch: int, out_ch: int, device=None, dtype=None) -> None:
        super().__init__()
        self.up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)
        self.conv = nn.Conv2d(in_ch, out_ch, 3, 1, 1, bias=False, device=device, dtype=dtype)
        self.act = act_layer("lrelu")


class UpConvNormAct(nn.Sequential):
    """M_vis head "Deconv k5": nearest ×2 → Conv5×5 + IN + ReLU.

    Shape: (B, in_ch, H, W) -> (B, out_ch, 2H, 2W)
    """

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int = 5, device=None, dtype=None) -> None:
        super().__init__()
        self.up = nn.Upsample(scale_factor=2, mode="nearest")
        self.conv = ConvNormAct(in_ch, out_ch, kernel_size, device=device, dtype=dtype)


class ConvTNormAct(nn.Sequential):
    """Hourglass entry: ConvTranspose2d(k4, s2, p1, no bias) → IN → LeakyReLU(0.1).

    Shape: (B, in_ch, H, W) -> (B, out_ch, 2H, 2W)
    """

    def __init__(self, in_ch: int, out_ch: int, device=None, dtype=None) -> None:
        super().__init__()
        self.conv = nn.ConvTranspose2d(in_ch, out_ch, 4, 2, 1, bias=False, device=device, dtype=dtype)
        self.norm = norm_layer("in", out_ch)
        self.act = act_layer("lrelu")


def upsample_bicubic2(x: Tensor) -> Tensor:
    """Hourglass "Deconv, no conv": bicubic ×2 with align_corners=True. (B, C, H, W) -> (B, C, 2H, 2W)."""
    return F.interpolate(x, scale_factor=2.0, mode="bicubic", align_corners=True)


def tile_code(z: Tensor, height: int, width: int) -> Tensor:
    """Broadcast a code (B, C) to a constant map (B, C, height, width) (a view, no copy)."""
    return z[:, :, None, None].expand(-1, -1, height, width)


@torch.no_grad()
def kaiming_init_(module: nn.Module) -> nn.Module:
    """Kaiming-normal (fan_in, gain √2) on every conv weight of ``module``, zero conv biases (notes §1).

    Linear layers keep PyTorch's default init. Works on the meta device (no-op).
    """
    for m in module.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d)):
            nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
    return module
