"""Group 1, the global lighting autoencoder on the 3×32×128 sky dome (reference notes §2.1, §2.3, §2.4).

All inputs and outputs are in the log-compressed space ``T`` of SPEC §2.5. Channel counts are the
paper's, scaled by ``cfg.width`` (SPEC §6); code sizes never scale.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable

import torch
from torch import Tensor, nn

from model.config import DOME_H, DOME_W, Z_SKY, Z_SUN, GlobalAEConfig
from model.errors import check_shape
from model.nets.blocks import ConvNormAct, UpConv, kaiming_init_, res_blocks, tile_code

__all__ = ["CodeEncoder", "GlobalEncoder", "SkyDecoder", "SkyEncoder", "SunDecoder", "SunEncoder"]


class CodeEncoder(nn.Module):
    """Panorama → code, the layer list shared by E_sky, E_sun (notes §2.1) and E_local (§2.2).

    Five stages, four stride-2 convs (32×128 → 2×8, or 64×128 → 4×8), then a global average pool.
    The deep R×2 stage uses ``deep_norm``: "none" for the global encoders, "in" for E_local.

    Shape:
        (B, 3, H, W) -> (B, c_out), H and W multiples of 16.
    """

    def __init__(
        self,
        c_out: int,
        ch: Callable[[int], int],
        deep_norm: str,
        in_size: tuple[int, int],
        device=None,
        dtype=None,
    ) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        self.c_out = c_out
        self.in_size = in_size
        c32, c64, c128 = ch(32), ch(64), ch(128)
        self.layers = nn.Sequential(OrderedDict([
            ("conv1_1", ConvNormAct(3, c32, 5, **dd)),
            ("res1", res_blocks(1, c32, **dd)),
            ("conv1_2", ConvNormAct(c32, c64, 3, stride=2, **dd)),
            ("conv2_1", ConvNormAct(c64, c64, 3, **dd)),
            ("res2", res_blocks(1, c64, **dd)),
            ("conv2_2", ConvNormAct(c64, c128, 3, stride=2, **dd)),
            ("conv3_1", ConvNormAct(c128, c128, 3, **dd)),
            ("res3", res_blocks(1, c128, **dd)),
            ("conv3_2", ConvNormAct(c128, c128, 3, stride=2, **dd)),
            ("conv4_1", ConvNormAct(c128, c128, 3, **dd)),
            ("res4", res_blocks(2, c128, norm=deep_norm, **dd)),
            ("conv4_2", ConvNormAct(c128, c64, 3, stride=2, norm="none", **dd)),
            ("conv5", ConvNormAct(c64, c_out, 3, norm="none", act="none", **dd)),
        ]))
        kaiming_init_(self)

    def forward(self, x: Tensor) -> Tensor:
        check_shape(x, ["B", 3, *self.in_size], f"{type(self).__name__} input")
        return self.layers(x).mean(dim=(2, 3))


class GlobalEncoder(CodeEncoder):
    """Sky dome (B, 3, 32, 128) log-HDR → code (B, c_out); E_sky, E_sun and the info encoders."""

    def __init__(self, cfg: GlobalAEConfig, c_out: int, device=None, dtype=None) -> None:
        super().__init__(c_out, cfg.channels, "none", (DOME_H, DOME_W), device=device, dtype=dtype)


class SkyEncoder(GlobalEncoder):
    """E_sky: log of the sun-clipped dome ``T(min(H, 1))`` (B, 3, 32, 128) → z_sky (B, 16)."""

    def __init__(self, cfg: GlobalAEConfig, device=None, dtype=None) -> None:
        super().__init__(cfg, Z_SKY, device=device, dtype=dtype)


class SunEncoder(GlobalEncoder):
    """E_sun: log of the full dome ``T(H)`` (B, 3, 32, 128) → z_sun (B, 45)."""

    def __init__(self, cfg: GlobalAEConfig, device=None, dtype=None) -> None:
        super().__init__(cfg, Z_SUN, device=device, dtype=dtype)


class SkyDecoder(nn.Module):
    """D_sky: z_sky (B, 16) → sky dome (B, 3, 32, 128) in log space (notes §2.3).

    FC to an 8×4×16 map, three [conv, R×2, bilinear up-conv] stages, then conv, R×2 (no norm),
    conv (no norm), output conv.
    """

    def __init__(self, cfg: GlobalAEConfig, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        ch = cfg.channels
        c8, c16, c32, c64, c128 = ch(8), ch(16), ch(32), ch(64), ch(128)
        self.seed_shape = (c8, DOME_H // 8, DOME_W // 8)
        self.fc = nn.Linear(Z_SKY, c8 * (DOME_H // 8) * (DOME_W // 8), **dd)
        self.layers = nn.Sequential(OrderedDict([
            ("conv1", ConvNormAct(c8, c64, 3, **dd)),
            ("res1", res_blocks(2, c64, **dd)),
            ("up1", UpConv(c64, c64, **dd)),
            ("conv2", ConvNormAct(c64, c128, 3, **dd)),
            ("res2", res_blocks(2, c128, **dd)),
            ("up2", UpConv(c128, c128, **dd)),
            ("conv3", ConvNormAct(c128, c64, 3, **dd)),
            ("res3", res_blocks(2, c64, **dd)),
            ("up3", UpConv(c64, c64, **dd)),
            ("conv4", ConvNormAct(c64, c32, 3, **dd)),
            ("res4", res_blocks(2, c32, norm="none", **dd)),
            ("out1", ConvNormAct(c32, c16, 3, norm="none", **dd)),
            ("out2", ConvNormAct(c16, 3, 3, norm="none", act="none", **dd)),
        ]))
        kaiming_init_(self)

    def forward(self, z_sky: Tensor) -> Tensor:
        check_shape(z_sky, ["B", Z_SKY], "z_sky")
        return self.layers(self.fc(z_sky).view(-1, *self.seed_shape))


class SunDecoder(nn.Module):
    """D_sun: (z_sun (B, 45), M_sun (B, 1, 32, 128)) → sun dome (B, 3, 32, 128) in log space (notes §2.4).

    The code is tiled over the dome and concatenated with the mask as [z_sun tiles, M_sun]; the whole
    decoder runs at 32×128.
    """

    def __init__(self, cfg: GlobalAEConfig, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        ch = cfg.channels
        c16, c32, c64, c128 = ch(16), ch(32), ch(64), ch(128)
        self.layers = nn.Sequential(OrderedDict([
            ("conv1", ConvNormAct(Z_SUN + 1, c64, 3, **dd)),
            ("res1", res_blocks(1, c64, **dd)),
            ("conv2", ConvNormAct(c64, c128, 3, **dd)),
            ("res2", res_blocks(1, c128, **dd)),
            ("conv3", ConvNormAct(c128, c64, 3, **dd)),
            ("res3", res_blocks(1, c64, **dd)),
            ("conv4", ConvNormAct(c64, c32, 3, **dd)),
            ("res4", res_blocks(2, c32, norm="none", **dd)),
            ("out1", ConvNormAct(c32, c16, 3, norm="none", **dd)),
            ("out2", ConvNormAct(c16, 3, 3, norm="none", act="none", **dd)),
        ]))
        kaiming_init_(self)

    def forward(self, z_sun: Tensor, M_sun: Tensor) -> Tensor:
        check_shape(z_sun, ["B", Z_SUN], "z_sun")
        check_shape(M_sun, [z_sun.shape[0], 1, DOME_H, DOME_W], "M_sun")
        x = torch.cat([tile_code(z_sun, DOME_H, DOME_W), M_sun.to(z_sun.dtype)], dim=1)
        return self.layers(x)
