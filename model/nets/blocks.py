"""Building blocks shared by all networks (reference notes §1).

The paper's blocks pad with zeros ("same" padding for odd kernels, 1 for the k=4/s=2 down-sampling). The sphere
blocks at the end (``SphereConv2d``, ``CondConvNormAct``, ``CondResBlock``, ``SphereUpConv``) pad as the sphere
continues (:func:`sphere_pad`: columns wrap, rows by edge) and take a code through :class:`FiLM` after each norm.
``InstanceNorm2d`` is PyTorch's default (no affine, no running stats), so train and eval behave alike;
``GroupNorm`` uses ``gcd(32, C)`` groups so that every width builds (SPEC §6).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "PADS",
    "CondConvNormAct",
    "CondResBlock",
    "CondSequential",
    "ConvNormAct",
    "ConvTNormAct",
    "FiLM",
    "SphereConv2d",
    "SphereUpConv",
    "HourglassResBlock",
    "ResBlock",
    "UpConv",
    "UpConvNormAct",
    "act_layer",
    "cond_res_blocks",
    "kaiming_init_",
    "norm_layer",
    "res_blocks",
    "sphere_pad",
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



# --- sphere-aware, code-conditioned blocks (the "sphere" decoders of model.config) ----------------------------------

PADS = ("pole", "replicate", "zero")
"""Row padding at a panorama's top or bottom edge (:func:`sphere_pad`)."""


def _edge_rows(x: Tensor, p: int, edge: str, top: bool) -> Tensor:
    rows = x[..., :p, :] if top else x[..., -p:, :]
    if edge == "pole":
        if x.shape[-1] % 2:
            raise ValueError(f"sphere_pad: pole padding needs an even width, got {x.shape[-1]}")
        return rows.flip(-2).roll(x.shape[-1] // 2, dims=-1)
    if edge == "replicate":
        one = x[..., :1, :] if top else x[..., -1:, :]
        return one.expand(*x.shape[:-2], p, x.shape[-1])
    if edge == "zero":
        return torch.zeros_like(rows)
    raise ValueError(f"sphere_pad: edge padding must be one of {PADS}, got {edge!r}")


def sphere_pad(x: Tensor, p: int, top: str = "pole", bottom: str = "replicate") -> Tensor:
    """Pad an equirectangular map by ``p`` on every side as the sphere continues.

    Columns wrap (azimuth is periodic). Rows, by edge: ``"pole"`` for an edge that is a pole of the sphere (the
    rows beyond it are the edge rows mirrored and turned by half a revolution: the point one row past the zenith
    at azimuth a is the first row at a + 180°; needs an even width); ``"replicate"`` for an edge that is not
    (the dome's horizon: the map continues flat); ``"zero"`` zeros. Rows are padded first, so the corners wrap too.

    Shape:
        (B, C, H, W) -> (B, C, H + 2p, W + 2p)
    """
    if p == 0:
        return x
    if x.shape[-2] < p or x.shape[-1] < p:
        raise ValueError(f"sphere_pad: a map of {tuple(x.shape[-2:])} cannot be padded by {p}")
    x = torch.cat([_edge_rows(x, p, top, True), x, _edge_rows(x, p, bottom, False)], dim=-2)
    return torch.cat([x[..., -p:], x, x[..., :p]], dim=-1)


class SphereConv2d(nn.Module):
    """Stride-1 Conv2d with odd ``kernel_size`` on :func:`sphere_pad`-ded input: the output keeps the map's size and
    commutes with rolls in azimuth exactly. Shape: (B, in_ch, H, W) -> (B, out_ch, H, W)."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int = 3, top: str = "pole", bottom: str = "replicate",
                 bias: bool = True, device=None, dtype=None) -> None:
        super().__init__()
        if kernel_size % 2 != 1:
            raise ValueError(f"SphereConv2d: kernel_size must be odd, got {kernel_size}")
        self.top, self.bottom, self.pad = top, bottom, kernel_size // 2
        self.conv = nn.Conv2d(in_ch, out_ch, kernel_size, 1, 0, bias=bias, device=device, dtype=dtype)

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(sphere_pad(x, self.pad, self.top, self.bottom))


class FiLM(nn.Module):
    """Code-predicted per-channel scale and bias: ``x * (1 + gamma(z)) + beta(z)``, one Linear(z_dim, 2C).

    Applied after a normalisation it restores what the norm takes out (per-channel level and contrast) as a
    function of the code, so the code cannot be erased. Initialised small (weights N(0, (0.2 / sqrt(z_dim))^2),
    zero bias): near the identity, yet already code-dependent.

    Shape: x (B, C, H, W), z (B, z_dim) -> (B, C, H, W)
    """

    def __init__(self, z_dim: int, channels: int, device=None, dtype=None) -> None:
        super().__init__()
        self.fc = nn.Linear(z_dim, 2 * channels, device=device, dtype=dtype)
        with torch.no_grad():
            if not self.fc.weight.is_meta:
                nn.init.normal_(self.fc.weight, std=0.2 / math.sqrt(z_dim))
                nn.init.zeros_(self.fc.bias)

    def forward(self, x: Tensor, z: Tensor) -> Tensor:
        gamma, beta = self.fc(z.to(x.dtype)).chunk(2, dim=1)
        return x * (1 + gamma[:, :, None, None]) + beta[:, :, None, None]


class CondConvNormAct(nn.Module):
    """Sphere-padded conv, norm, FiLM from the code (only where there is a norm), activation.

    Shape: x (B, in_ch, H, W), z (B, z_dim) -> (B, out_ch, H, W)
    """

    takes_code = True

    def __init__(self, in_ch: int, out_ch: int, z_dim: int, kernel_size: int = 3, norm: str = "in",
                 act: str = "relu", top: str = "pole", bottom: str = "replicate", device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        self.conv = SphereConv2d(in_ch, out_ch, kernel_size, top, bottom, **dd)
        self.norm = norm_layer(norm, out_ch, **dd)
        self.film = FiLM(z_dim, out_ch, **dd) if norm != "none" else None
        self.act = act_layer(act)

    def forward(self, x: Tensor, z: Tensor) -> Tensor:
        x = self.norm(self.conv(x))
        if self.film is not None:
            x = self.film(x, z)
        return self.act(x)


class CondResBlock(nn.Module):
    """Res. I of :class:`ResBlock` built from :class:`CondConvNormAct`: ``x + C(no act)(C(x, z), z)``."""

    takes_code = True

    def __init__(self, dim: int, z_dim: int, norm: str = "in", top: str = "pole", bottom: str = "replicate",
                 device=None, dtype=None) -> None:
        super().__init__()
        kw = {"norm": norm, "top": top, "bottom": bottom, "device": device, "dtype": dtype}
        self.conv1 = CondConvNormAct(dim, dim, z_dim, 3, act="relu", **kw)
        self.conv2 = CondConvNormAct(dim, dim, z_dim, 3, act="none", **kw)

    def forward(self, x: Tensor, z: Tensor) -> Tensor:
        return x + self.conv2(self.conv1(x, z), z)


def cond_res_blocks(n: int, dim: int, z_dim: int, norm: str = "in", top: str = "pole", bottom: str = "replicate",
                    device=None, dtype=None) -> "CondSequential":
    """``n`` :class:`CondResBlock` in sequence."""
    return CondSequential(*(CondResBlock(dim, z_dim, norm, top, bottom, device=device, dtype=dtype) for _ in range(n)))


class SphereUpConv(nn.Module):
    """"Deconv k3 s1" on the sphere: bilinear ×2 (align_corners=False) of the :func:`sphere_pad`-ded map (so the
    seam interpolates across the wrap), a sphere-padded 3×3 conv without bias, LeakyReLU(0.1).

    Shape: (B, in_ch, H, W) -> (B, out_ch, 2H, 2W)
    """

    def __init__(self, in_ch: int, out_ch: int, top: str = "pole", bottom: str = "replicate",
                 device=None, dtype=None) -> None:
        super().__init__()
        self.top, self.bottom = top, bottom
        self.conv = SphereConv2d(in_ch, out_ch, 3, top, bottom, bias=False, device=device, dtype=dtype)
        self.act = act_layer("lrelu")

    def forward(self, x: Tensor) -> Tensor:
        up = F.interpolate(sphere_pad(x, 1, self.top, self.bottom), scale_factor=2.0, mode="bilinear",
                           align_corners=False)[..., 2:-2, 2:-2]
        return self.act(self.conv(up))


class CondSequential(nn.Sequential):
    """``nn.Sequential`` whose forward(x, z) hands the code to the modules that take one (``takes_code``)."""

    takes_code = True

    def forward(self, x: Tensor, z: Tensor) -> Tensor:  # type: ignore[override]
        for m in self:
            x = m(x, z) if getattr(m, "takes_code", False) else m(x)
        return x
