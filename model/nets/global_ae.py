"""Group 1, the global lighting autoencoder on the 3×32×128 sky dome (reference notes §2.1, §2.3, §2.4).

All inputs and outputs are in the log-compressed space ``T`` of SPEC §2.5. Channel counts are the
paper's, scaled by ``cfg.width`` (SPEC §6); code sizes never scale. ``cfg.decoder`` picks the paper's decoders
(:class:`SkyDecoder`, :class:`SunDecoder`) or the sphere decoders (:class:`SphereSkyDecoder`,
:class:`SphereSunDecoder`, ``model.config.SPHERE_DECODER_NOTES``).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable

import torch
from torch import Tensor, nn

from model.config import DOME_H, DOME_W, Z_SKY, Z_SUN, GlobalAEConfig
from model.errors import check_shape
from model.lighting.frame import elaz_to_dir
from model.nets.blocks import (CondConvNormAct, CondSequential, ConvNormAct, SphereUpConv, UpConv, cond_res_blocks,
                               kaiming_init_, res_blocks, tile_code)

__all__ = ["CodeEncoder", "GlobalEncoder", "SkyDecoder", "SkyEncoder", "SphereSkyDecoder", "SphereSunDecoder",
           "SunDecoder", "SunEncoder", "sky_decoder", "sun_decoder"]


class CodeEncoder(nn.Module):
    """Panorama → code, the layer list shared by E_sky, E_sun (notes §2.1) and E_local (§2.2).

    Five stages, four stride-2 convs (32×128 → 2×8, or 64×128 → 4×8), then a global average pool.
    The deep R×2 stage uses ``deep_norm``: "none" for the global encoders, "in" for E_local.

    ``level_stats`` (the sphere presets): the first layer's InstanceNorm takes each channel's level out of the
    map, and in log space an exposure or a colour cast is such a level, so the code could only learn it from
    the zero padding at the borders. With it, the input's per-channel means over ``LEVEL_BANDS`` bands of rows
    and its per-channel standard deviation (``3 * (LEVEL_BANDS + 1)`` numbers) go through a linear layer that is
    added to the code.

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
        level_stats: bool = False,
    ) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        self.c_out = c_out
        self.in_size = in_size
        self.level = nn.Linear(3 * (LEVEL_BANDS + 1), c_out, **dd) if level_stats else None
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
        z = self.layers(x).mean(dim=(2, 3))
        if self.level is None:
            return z
        return z + self.level(level_stats(x).to(z.dtype))


LEVEL_BANDS = 4
"""Bands of rows whose per-channel means :func:`level_stats` reports (the dome: 8 rows, about 22° each)."""


def level_stats(x: Tensor) -> Tensor:
    """(B, 3, H, W) → (B, 3·(LEVEL_BANDS + 1)): per-channel means over ``LEVEL_BANDS`` equal bands of rows, top to
    bottom, then per-channel standard deviations over the whole map (computed in float32)."""
    B, C, H, W = x.shape
    xf = x.float()
    bands = xf.view(B, C, LEVEL_BANDS, H // LEVEL_BANDS, W).mean(dim=(-2, -1)).flatten(1)
    return torch.cat([bands, xf.std(dim=(2, 3))], 1)


class GlobalEncoder(CodeEncoder):
    """Sky dome (B, 3, 32, 128) log-HDR → code (B, c_out); E_sky, E_sun and the info encoders."""

    def __init__(self, cfg: GlobalAEConfig, c_out: int, device=None, dtype=None) -> None:
        super().__init__(c_out, cfg.channels, "none", (DOME_H, DOME_W), device=device, dtype=dtype,
                         level_stats=cfg.decoder == "sphere")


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
    conv (no norm), output conv. The sun's direction, which every D_sky is handed, is not an input of this one.
    """

    takes_sun = False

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

    def forward(self, z_sky: Tensor, sun_dir: Tensor | None = None, present: Tensor | None = None) -> Tensor:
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


DOME_PAD = {"top": "pole", "bottom": "replicate"}
"""Row padding of the dome's sphere decoders: row 0 borders the zenith (a pole), row 31 the horizon (not one)."""


class _LevelHead(nn.Module):
    """A code-predicted RGB level (B, 3, 1, 1), added to a decoder's output: the per-channel level that no
    normalisation can touch. Starts at zero."""

    def __init__(self, z_dim: int, device=None, dtype=None) -> None:
        super().__init__()
        self.fc = nn.Linear(z_dim, 3, device=device, dtype=dtype)
        with torch.no_grad():
            if not self.fc.weight.is_meta:
                nn.init.normal_(self.fc.weight, std=0.2 / math.sqrt(z_dim))
                nn.init.zeros_(self.fc.bias)

    def forward(self, z: Tensor) -> Tensor:
        return self.fc(z)[:, :, None, None]


def dome_geometry(sun_dir: Tensor | None, present: Tensor | None, B: int, h: int, w: int, device=None,
                  dtype=torch.float32) -> Tensor:
    """Sun-relative geometry of an h×w grid over the dome (pixel centres at the dome grid's elevations 90°…0° and
    SPEC §2.2 azimuths): channels [present·cos(angle to the sun), present, sin(elevation)], (B, 3, h, w). Rows
    without a sun (``present`` False, or no ``sun_dir``) carry zeros in the first two channels."""
    r = torch.arange(h, device=device, dtype=torch.float64)
    c = torch.arange(w, device=device, dtype=torch.float64)
    el = (math.pi / 2) * (1 - (r + 0.5) / h)
    az = (c + 0.5) / w * 2 * math.pi - math.pi
    el, az = torch.meshgrid(el, az, indexing="ij")
    d = elaz_to_dir(el, az).permute(2, 0, 1)  # (3, h, w), SPEC §2.1 frame
    sin_el = el.sin().to(dtype).expand(B, 1, h, w)
    if sun_dir is None:
        return torch.cat([torch.zeros(B, 2, h, w, device=device, dtype=dtype), sin_el], 1)
    p = torch.ones(B, device=device, dtype=torch.bool) if present is None else present.to(device).bool()
    cos_g = torch.einsum("bk,khw->bhw", sun_dir.to(device, torch.float64), d).to(dtype)[:, None]
    pf = p.to(dtype)[:, None, None, None]
    return torch.cat([cos_g * pf, pf.expand(B, 1, h, w), sin_el], 1)


class SphereSkyDecoder(nn.Module):
    """D_sky, sphere version: (z_sky (B, 16), the sun's direction) → sky dome (B, 3, 32, 128) in log space.

    The paper's stages (FC to an 8×4×16 map, three [conv, R×2, up-conv] stages, conv, R×2 (no norm), conv (no
    norm), output conv) with sphere padding (:data:`DOME_PAD`), seam-exact up-sampling, FiLM on z_sky after every
    norm, a code-predicted RGB level added to the output, and the sun-relative geometry (:func:`dome_geometry`)
    concatenated to the input of each stage (4×16, 8×32, 16×64, 32×128): a clear sky's brightness follows the angle
    to the sun (circumsolar region, the anti-solar side), which a code pooled over the dome cannot place. Without a
    sun (``present`` False) the geometry is elevation alone.
    """

    takes_sun = True
    GEOMETRY = 3

    def __init__(self, cfg: GlobalAEConfig, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype, **DOME_PAD}
        ch = cfg.channels
        c8, c16, c32, c64, c128 = ch(8), ch(16), ch(32), ch(64), ch(128)
        z, g = Z_SKY, self.GEOMETRY
        self.seed_shape = (c8, DOME_H // 8, DOME_W // 8)
        self.fc = nn.Linear(Z_SKY, c8 * (DOME_H // 8) * (DOME_W // 8), device=device, dtype=dtype)
        self.stages = nn.ModuleList([
            CondSequential(OrderedDict([
                ("conv1", CondConvNormAct(c8 + g, c64, z, **dd)),
                ("res1", cond_res_blocks(2, c64, z, **dd)),
                ("up1", SphereUpConv(c64, c64, **dd))])),
            CondSequential(OrderedDict([
                ("conv2", CondConvNormAct(c64 + g, c128, z, **dd)),
                ("res2", cond_res_blocks(2, c128, z, **dd)),
                ("up2", SphereUpConv(c128, c128, **dd))])),
            CondSequential(OrderedDict([
                ("conv3", CondConvNormAct(c128 + g, c64, z, **dd)),
                ("res3", cond_res_blocks(2, c64, z, **dd)),
                ("up3", SphereUpConv(c64, c64, **dd))])),
            CondSequential(OrderedDict([
                ("conv4", CondConvNormAct(c64 + g, c32, z, **dd)),
                ("res4", cond_res_blocks(2, c32, z, norm="none", **dd)),
                ("out1", CondConvNormAct(c32, c16, z, norm="none", **dd)),
                ("out2", CondConvNormAct(c16, 3, z, norm="none", act="none", **dd))])),
        ])
        self.level = _LevelHead(Z_SKY, device=device, dtype=dtype)
        kaiming_init_(self)

    def forward(self, z_sky: Tensor, sun_dir: Tensor | None = None, present: Tensor | None = None) -> Tensor:
        check_shape(z_sky, ["B", Z_SKY], "z_sky")
        B = z_sky.shape[0]
        if sun_dir is not None:
            check_shape(sun_dir, [B, 3], "sun_dir")
        x = self.fc(z_sky).view(-1, *self.seed_shape)
        for stage in self.stages:
            geo = dome_geometry(sun_dir, present, B, x.shape[-2], x.shape[-1], x.device, x.dtype)
            x = stage(torch.cat([x, geo], 1), z_sky)
        return x + self.level(z_sky)


class SphereSunDecoder(nn.Module):
    """D_sun, sphere version: (z_sun (B, 45), M_sun (B, 1, 32, 128)) → sun dome (B, 3, 32, 128) in log space.

    Input [M_sun, sin(elevation) of each row]; the paper's stages at 32×128 with sphere padding
    (:data:`DOME_PAD`), FiLM on z_sun after every norm and a code-predicted RGB level; the output is multiplied
    by M_sun. Every layer commutes with azimuth rolls, so rolling M_sun by k columns rolls the output by k.
    """

    def __init__(self, cfg: GlobalAEConfig, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype, **DOME_PAD}
        ch = cfg.channels
        c16, c32, c64, c128 = ch(16), ch(32), ch(64), ch(128)
        z = Z_SUN
        el = (90.0 - (torch.arange(DOME_H, dtype=torch.float64) + 0.5) * 180.0 / (2 * DOME_H)).deg2rad().sin()
        self.register_buffer("sin_el", el.to(device=device, dtype=dtype or torch.float32).view(1, 1, DOME_H, 1)
                             .expand(1, 1, DOME_H, DOME_W).clone(), persistent=False)
        self.layers = CondSequential(OrderedDict([
            ("conv1", CondConvNormAct(2, c64, z, **dd)),
            ("res1", cond_res_blocks(1, c64, z, **dd)),
            ("conv2", CondConvNormAct(c64, c128, z, **dd)),
            ("res2", cond_res_blocks(1, c128, z, **dd)),
            ("conv3", CondConvNormAct(c128, c64, z, **dd)),
            ("res3", cond_res_blocks(1, c64, z, **dd)),
            ("conv4", CondConvNormAct(c64, c32, z, **dd)),
            ("res4", cond_res_blocks(2, c32, z, norm="none", **dd)),
            ("out1", CondConvNormAct(c32, c16, z, norm="none", **dd)),
            ("out2", CondConvNormAct(c16, 3, z, norm="none", act="none", **dd)),
        ]))
        self.level = _LevelHead(Z_SUN, device=device, dtype=dtype)
        kaiming_init_(self)

    def forward(self, z_sun: Tensor, M_sun: Tensor) -> Tensor:
        check_shape(z_sun, ["B", Z_SUN], "z_sun")
        check_shape(M_sun, [z_sun.shape[0], 1, DOME_H, DOME_W], "M_sun")
        M = M_sun.to(z_sun.dtype)
        x = torch.cat([M, self.sin_el.to(M.dtype).expand(M.shape[0], -1, -1, -1)], dim=1)
        return (self.layers(x, z_sun) + self.level(z_sun)) * M


def sky_decoder(cfg: GlobalAEConfig, device=None, dtype=None) -> nn.Module:
    """D_sky of ``cfg.decoder``."""
    return (SphereSkyDecoder if cfg.decoder == "sphere" else SkyDecoder)(cfg, device=device, dtype=dtype)


def sun_decoder(cfg: GlobalAEConfig, device=None, dtype=None) -> nn.Module:
    """D_sun of ``cfg.decoder``."""
    return (SphereSunDecoder if cfg.decoder == "sphere" else SunDecoder)(cfg, device=device, dtype=dtype)
