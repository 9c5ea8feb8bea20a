"""Group 2, the local content autoencoder on 3×64×128 local panoramas (reference notes §2.2, §2.5, §2.6).

Panoramas and R_app's output are in the log space ``T`` of SPEC §2.5; D_sil outputs probabilities.
Inputs with N pixels per image are flattened to a batch of B·N by the caller. ``cfg.decoder`` picks the paper's
decoders or the sphere decoders (:class:`SphereSilhouetteDecoder`, :class:`SphereLocalRenderer`,
``model.config.SPHERE_DECODER_NOTES``).
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import Tensor, nn

from model.config import PANO_H, PANO_W, Z_LOCAL, Z_SKY, Z_SUN, LocalAEConfig
from model.errors import check_shape
from model.nets.blocks import (CondConvNormAct, CondSequential, ConvNormAct, SphereUpConv, UpConv, cond_res_blocks,
                               kaiming_init_, res_blocks, tile_code)
from model.nets.global_ae import CodeEncoder

__all__ = ["LocalEncoder", "LocalRenderer", "SilhouetteDecoder", "SphereLocalRenderer", "SphereSilhouetteDecoder",
           "appearance_renderer", "silhouette_decoder"]



def _check_app_inputs(z_local: Tensor, z_sky: Tensor, z_sun: Tensor, M_cos: Tensor) -> None:
    """Shapes of R_app's inputs (both variants): (B, 64), (B, 16), (B, 45), (B, 1, 64, 128)."""
    check_shape(z_local, ["B", Z_LOCAL], "z_local")
    b = z_local.shape[0]
    check_shape(z_sky, [b, Z_SKY], "z_sky")
    check_shape(z_sun, [b, Z_SUN], "z_sun")
    check_shape(M_cos, [b, 1, PANO_H, PANO_W], "M_cos")

class LocalEncoder(CodeEncoder):
    """E_local: local panorama (B, 3, 64, 128) log space → z_local (B, 64) (notes §2.2).

    The layer list of E_sky/E_sun with an instance-normalised deep R×2 stage.
    """

    def __init__(self, cfg: LocalAEConfig, device=None, dtype=None) -> None:
        super().__init__(Z_LOCAL, cfg.channels, "in", (PANO_H, PANO_W), device=device, dtype=dtype,
                         level_stats=cfg.decoder == "sphere")


class SilhouetteDecoder(nn.Module):
    """D_sil: z_local (B, 64) → silhouette M_sil (B, 1, 64, 128), probabilities in (0, 1), 1 = local geometry.

    FC to an 8×4×8 map, four [conv, nearest ×2, R×2] stages, two output convs, sigmoid (notes §2.5).
    """

    def __init__(self, cfg: LocalAEConfig, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        ch = cfg.channels
        c8, c16, c32, c64 = ch(8), ch(16), ch(32), ch(64)
        self.seed_shape = (c8, PANO_H // 16, PANO_W // 16)
        self.fc = nn.Linear(Z_LOCAL, c8 * (PANO_H // 16) * (PANO_W // 16), **dd)
        stages = []
        for i, (ci, co) in enumerate([(c8, c32), (c32, c64), (c64, c64), (c64, c32)], start=1):
            stages += [
                (f"conv{i}", ConvNormAct(ci, co, 3, **dd)),
                (f"up{i}", nn.Upsample(scale_factor=2, mode="nearest")),
                (f"res{i}", res_blocks(2, co, **dd)),
            ]
        stages += [
            ("out1", ConvNormAct(c32, c16, 3, norm="none", **dd)),
            ("out2", ConvNormAct(c16, 1, 3, norm="none", act="none", **dd)),
        ]
        self.layers = nn.Sequential(OrderedDict(stages))

    def forward(self, z_local: Tensor) -> Tensor:
        check_shape(z_local, ["B", Z_LOCAL], "z_local")
        return torch.sigmoid(self.layers(self.fc(z_local).view(-1, *self.seed_shape)))


class LocalRenderer(nn.Module):
    """R_app: (z_local, z_sky, z_sun, M_cos) → appearance P_app (B, 3, 64, 128) in log space (notes §2.6).

    ``content``: [z_local, z_sky] → FC → 8×8×16 map → three [conv, R×2, bilinear up-conv] stages →
    conv, R×2 (no norm), at 64×128. ``shading``: [features, tiled z_sun, M_cos] → four [conv, R×2]
    stages → conv (no norm) → output conv. M_cos comes in at full resolution; M_sun is not an input.

    Args (forward):
        z_local: (B, 64).  z_sky: (B, 16).  z_sun: (B, 45).  M_cos: (B, 1, 64, 128) in [0, 1].
    """

    def __init__(self, cfg: LocalAEConfig, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        ch = cfg.channels
        c8, c16, c32, c64, c128 = ch(8), ch(16), ch(32), ch(64), ch(128)
        self.seed_shape = (c8, PANO_H // 8, PANO_W // 8)
        self.fc = nn.Linear(Z_LOCAL + Z_SKY, c8 * (PANO_H // 8) * (PANO_W // 8), **dd)
        self.content = nn.Sequential(OrderedDict([
            ("conv1", ConvNormAct(c8, c64, 3, **dd)),
            ("res1", res_blocks(2, c64, **dd)),
            ("up1", UpConv(c64, c64, **dd)),
            ("conv2", ConvNormAct(c64, c128, 3, **dd)),
            ("res2", res_blocks(2, c128, **dd)),
            ("up2", UpConv(c128, c128, **dd)),
            ("conv3", ConvNormAct(c128, c128, 3, **dd)),
            ("res3", res_blocks(2, c128, **dd)),
            ("up3", UpConv(c128, c128, **dd)),
            ("conv4", ConvNormAct(c128, c128, 3, **dd)),
            ("res4", res_blocks(2, c128, norm="none", **dd)),
        ]))
        self.shading = nn.Sequential(OrderedDict([
            ("conv5", ConvNormAct(c128 + Z_SUN + 1, c128, 3, **dd)),
            ("res5", res_blocks(2, c128, **dd)),
            ("conv6", ConvNormAct(c128, c128, 3, **dd)),
            ("res6", res_blocks(2, c128, **dd)),
            ("conv7", ConvNormAct(c128, c64, 3, **dd)),
            ("res7", res_blocks(2, c64, **dd)),
            ("conv8", ConvNormAct(c64, c32, 3, **dd)),
            ("res8", res_blocks(2, c32, **dd)),
            ("out1", ConvNormAct(c32, c16, 3, norm="none", **dd)),
            ("out2", ConvNormAct(c16, 3, 3, norm="none", act="none", **dd)),
        ]))

    def forward(self, z_local: Tensor, z_sky: Tensor, z_sun: Tensor, M_cos: Tensor) -> Tensor:
        _check_app_inputs(z_local, z_sky, z_sun, M_cos)
        x = self.content(self.fc(torch.cat([z_local, z_sky], dim=1)).view(-1, *self.seed_shape))
        x = torch.cat([x, tile_code(z_sun, PANO_H, PANO_W), M_cos.to(x.dtype)], dim=1)
        return self.shading(x)


PANO_PAD = {"top": "pole", "bottom": "pole"}
"""Row padding of the local panorama's sphere decoders: the full sphere, so both edges are poles."""


class SphereSilhouetteDecoder(nn.Module):
    """D_sil, sphere version: z_local (B, 64) → M_sil (B, 1, 64, 128) probabilities.

    The paper's stages (FC to an 8×4×8 map, four [conv, nearest ×2, R×2] stages, two output convs, sigmoid) with
    sphere padding (:data:`PANO_PAD`) and FiLM on z_local after every norm.
    """

    def __init__(self, cfg: LocalAEConfig, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype, **PANO_PAD}
        ch = cfg.channels
        c8, c16, c32, c64 = ch(8), ch(16), ch(32), ch(64)
        z = Z_LOCAL
        self.seed_shape = (c8, PANO_H // 16, PANO_W // 16)
        self.fc = nn.Linear(Z_LOCAL, c8 * (PANO_H // 16) * (PANO_W // 16), device=device, dtype=dtype)
        stages = []
        for i, (ci, co) in enumerate([(c8, c32), (c32, c64), (c64, c64), (c64, c32)], start=1):
            stages += [
                (f"conv{i}", CondConvNormAct(ci, co, z, **dd)),
                (f"up{i}", nn.Upsample(scale_factor=2, mode="nearest")),
                (f"res{i}", cond_res_blocks(2, co, z, **dd)),
            ]
        stages += [
            ("out1", CondConvNormAct(c32, c16, z, norm="none", **dd)),
            ("out2", CondConvNormAct(c16, 1, z, norm="none", act="none", **dd)),
        ]
        self.layers = CondSequential(OrderedDict(stages))
        kaiming_init_(self)

    def forward(self, z_local: Tensor) -> Tensor:
        check_shape(z_local, ["B", Z_LOCAL], "z_local")
        return torch.sigmoid(self.layers(self.fc(z_local).view(-1, *self.seed_shape), z_local))


class SphereLocalRenderer(nn.Module):
    """R_app, sphere version: (z_local, z_sky, z_sun, M_cos) → P_app (B, 3, 64, 128) in log space.

    ``content``: the paper's stages from an FC of [z_local, z_sky], FiLM on [z_local, z_sky]. ``shading``:
    [features, M_cos] (no tiled z_sun: a constant map is what a norm erases) → the paper's four [conv, R×2]
    stages and two output convs, FiLM on [z_local, z_sky, z_sun]. Sphere padding (:data:`PANO_PAD`) throughout.
    """

    def __init__(self, cfg: LocalAEConfig, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype, **PANO_PAD}
        ch = cfg.channels
        c8, c16, c32, c64, c128 = ch(8), ch(16), ch(32), ch(64), ch(128)
        zc, zs = Z_LOCAL + Z_SKY, Z_LOCAL + Z_SKY + Z_SUN
        self.seed_shape = (c8, PANO_H // 8, PANO_W // 8)
        self.fc = nn.Linear(zc, c8 * (PANO_H // 8) * (PANO_W // 8), device=device, dtype=dtype)
        self.content = CondSequential(OrderedDict([
            ("conv1", CondConvNormAct(c8, c64, zc, **dd)),
            ("res1", cond_res_blocks(2, c64, zc, **dd)),
            ("up1", SphereUpConv(c64, c64, **dd)),
            ("conv2", CondConvNormAct(c64, c128, zc, **dd)),
            ("res2", cond_res_blocks(2, c128, zc, **dd)),
            ("up2", SphereUpConv(c128, c128, **dd)),
            ("conv3", CondConvNormAct(c128, c128, zc, **dd)),
            ("res3", cond_res_blocks(2, c128, zc, **dd)),
            ("up3", SphereUpConv(c128, c128, **dd)),
            ("conv4", CondConvNormAct(c128, c128, zc, **dd)),
            ("res4", cond_res_blocks(2, c128, zc, norm="none", **dd)),
        ]))
        self.shading = CondSequential(OrderedDict([
            ("conv5", CondConvNormAct(c128 + 1, c128, zs, **dd)),
            ("res5", cond_res_blocks(2, c128, zs, **dd)),
            ("conv6", CondConvNormAct(c128, c128, zs, **dd)),
            ("res6", cond_res_blocks(2, c128, zs, **dd)),
            ("conv7", CondConvNormAct(c128, c64, zs, **dd)),
            ("res7", cond_res_blocks(2, c64, zs, **dd)),
            ("conv8", CondConvNormAct(c64, c32, zs, **dd)),
            ("res8", cond_res_blocks(2, c32, zs, **dd)),
            ("out1", CondConvNormAct(c32, c16, zs, norm="none", **dd)),
            ("out2", CondConvNormAct(c16, 3, zs, norm="none", act="none", **dd)),
        ]))
        kaiming_init_(self)

    def forward(self, z_local: Tensor, z_sky: Tensor, z_sun: Tensor, M_cos: Tensor) -> Tensor:
        _check_app_inputs(z_local, z_sky, z_sun, M_cos)
        zc = torch.cat([z_local, z_sky], dim=1)
        x = self.content(self.fc(zc).view(-1, *self.seed_shape), zc)
        x = torch.cat([x, M_cos.to(x.dtype)], dim=1)
        return self.shading(x, torch.cat([zc, z_sun], dim=1))


def silhouette_decoder(cfg: LocalAEConfig, device=None, dtype=None) -> nn.Module:
    """D_sil of ``cfg.decoder``."""
    return (SphereSilhouetteDecoder if cfg.decoder == "sphere" else SilhouetteDecoder)(cfg, device=device, dtype=dtype)


def appearance_renderer(cfg: LocalAEConfig, device=None, dtype=None) -> nn.Module:
    """R_app of ``cfg.decoder``."""
    return (SphereLocalRenderer if cfg.decoder == "sphere" else LocalRenderer)(cfg, device=device, dtype=dtype)
