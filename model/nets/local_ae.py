"""Group 2, the local content autoencoder on 3×64×128 local panoramas (reference notes §2.2, §2.5, §2.6).

Panoramas and R_app's output are in the log space ``T`` of SPEC §2.5; D_sil outputs probabilities.
Inputs with N pixels per image are flattened to a batch of B·N by the caller.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from torch import Tensor, nn

from model.config import PANO_H, PANO_W, Z_LOCAL, Z_SKY, Z_SUN, LocalAEConfig
from model.errors import check_shape
from model.nets.blocks import ConvNormAct, UpConv, res_blocks, tile_code
from model.nets.global_ae import CodeEncoder

__all__ = ["LocalEncoder", "LocalRenderer", "SilhouetteDecoder"]


class LocalEncoder(CodeEncoder):
    """E_local: local panorama (B, 3, 64, 128) log space → z_local (B, 64) (notes §2.2).

    The layer list of E_sky/E_sun with an instance-normalised deep R×2 stage.
    """

    def __init__(self, cfg: LocalAEConfig, device=None, dtype=None) -> None:
        super().__init__(Z_LOCAL, cfg.channels, "in", (PANO_H, PANO_W), device=device, dtype=dtype)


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
        check_shape(z_local, ["B", Z_LOCAL], "z_local")
        b = z_local.shape[0]
        check_shape(z_sky, [b, Z_SKY], "z_sky")
        check_shape(z_sun, [b, Z_SUN], "z_sun")
        check_shape(M_cos, [b, 1, PANO_H, PANO_W], "M_cos")
        x = self.content(self.fc(torch.cat([z_local, z_sky], dim=1)).view(-1, *self.seed_shape))
        x = torch.cat([x, tile_code(z_sun, PANO_H, PANO_W), M_cos.to(x.dtype)], dim=1)
        return self.shading(x)
