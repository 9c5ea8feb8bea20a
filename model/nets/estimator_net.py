"""Group 3, the spatially-varying estimator on the 3×240×320 photo (reference notes §2.7, SPEC §1, §2.4).

What runs once per image is split from what runs per pixel (timm ``forward_features`` style), so that
SPEC §5's compute rules fall out of the structure::

    F_global = net.forward_features(image)             # once per image
    M_vis = net.visibility(F_global)                   # only if visibility is asked for
    z_sky, z_sun, sun_logits = net.global_codes(F_global)
    F_local = net.local_features(F_global)             # only if pixels are asked for
    z_local = net.local_codes(F_local, xy_net)         # cheap, per pixel

Deliberate changes from the original (kept on purpose): M_vis is visibility (1 = lit); the sun head
has 257 outputs (256 cells + "no sun", logits, no softmax); the 3×3 patch is centred on the pixel's
cell (the original takes the rows [R−3, R) above it); patches of all pixels are gathered in one op; the last MLP layer has no activation; unused blocks are not built; nothing assumes CUDA.
"""

from __future__ import annotations

import itertools
from collections import OrderedDict
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.config import (
    F_GLOBAL_H,
    F_GLOBAL_W,
    F_LOCAL_H,
    F_LOCAL_W,
    IMAGE_H,
    IMAGE_W,
    N_SUN_CLASSES,
    PATCH_SIZE,
    Z_LOCAL,
    Z_SKY,
    Z_SUN,
    EstimatorNetConfig,
)
from model.errors import check_shape
from model.nets.blocks import ConvNormAct, UpConvNormAct, res_blocks
from model.nets.effnet import EffNetLite0Backbone
from model.nets.hourglass import LocalFeatureExtractor

__all__ = [
    "Backbone",
    "CodeHead",
    "CompactSunPositionHead",
    "EstimatorNet",
    "EstimatorOutput",
    "LocalCodeMLP",
    "SUN_POSITION_HEADS",
    "SunPositionHead",
    "VisibilityHead",
    "gather_patches",
    "pixel_cells",
]

_CELL = IMAGE_W // F_LOCAL_W  # 4 network pixels per F_local cell


def pixel_cells(xy_net: Tensor) -> Tensor:
    """F_local cell (column, row) of each pixel position, clamped to the 80×60 grid.

    Convention:
        - ``xy_net`` is (x right, y down) in the 320×240 grid, integer values at pixel centres (SPEC §2.4)
        - cell = clamp(floor((xy + 0.5) / 4), 0, (79, 59)); so pixels 0..3 are cell 0, -0.5 and 319.5
          are cells 0 and 79

    Args:
        xy_net: positions, shape (*, 2), float.
    Returns:
        cells, shape (*, 2), int64, (column, row).
    Example:
        >>> pixel_cells(torch.tensor([[0.0, 0.0], [319.0, 239.0], [-0.5, 239.5], [4.0, 3.0]])).tolist()
        [[0, 0], [79, 59], [0, 59], [1, 0]]
    """
    cells = torch.floor((xy_net.to(torch.float32) + 0.5) / _CELL).clamp(-1.0, float(max(F_LOCAL_W, F_LOCAL_H)))
    cells = cells.to(torch.int64)
    upper = torch.tensor([F_LOCAL_W - 1, F_LOCAL_H - 1], device=cells.device)
    return torch.minimum(cells.clamp(min=0), upper)


def gather_patches(F_local: Tensor, xy_net: Tensor) -> Tensor:
    """Pixel-aligned 3×3 patches of F_local for all pixels of all images, in one gather.

    Convention:
        - columns [C−1, C+2) around the pixel's cell (C, R) (see :func:`pixel_cells`)
        - rows [R−1, R+2) (SPEC §2.4)
        - at the borders the window is shifted inward, never padded
        - flattened channel-major: feature index = c·9 + 3·dy + dx

    Args:
        F_local: (B, C, 60, 80).
        xy_net: (B, N, 2), x right, y down in the 320×240 grid (SPEC §2.4). Non-finite values end up in
            a border cell; validate positions before calling.
    Returns:
        patches, shape (B, N, 9·C).
    """
    check_shape(F_local, ["B", "C", F_LOCAL_H, F_LOCAL_W], "F_local")
    B, C, H, W = F_local.shape
    check_shape(xy_net, [B, "N", 2], "xy_net")
    N = xy_net.shape[1]
    cells = pixel_cells(xy_net)
    col0 = (cells[..., 0] - 1).clamp(0, W - PATCH_SIZE)
    row0 = (cells[..., 1] - 1).clamp(0, H - PATCH_SIZE)
    offs = torch.arange(PATCH_SIZE, device=F_local.device)
    rows = row0[..., None, None] + offs[:, None]  # (B, N, 3, 1)
    cols = col0[..., None, None] + offs[None, :]  # (B, N, 1, 3)
    index = (rows * W + cols).reshape(B, 1, N * PATCH_SIZE * PATCH_SIZE).expand(B, C, -1)
    patches = torch.gather(F_local.flatten(2), 2, index)  # (B, C, N·9)
    return patches.view(B, C, N, PATCH_SIZE * PATCH_SIZE).transpose(1, 2).reshape(B, N, C * PATCH_SIZE**2)


class Backbone(nn.Module):
    """Image (B, 3, 240, 320) in [0, 1] → F_global (B, ch(512), 30, 40): C(7), three C(4, s2), R×n.

    All IN + ReLU. ``n = cfg.n_res_backbone`` (the code: 1, paper Table 8: 2).
    """

    def __init__(self, cfg: EstimatorNetConfig, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        ch = cfg.channels
        c64, c128, c256, c512 = ch(64), ch(128), ch(256), ch(512)
        self.out_channels = c512
        self.layers = nn.Sequential(OrderedDict([
            ("stem", ConvNormAct(3, c64, 7, **dd)),
            ("down1", ConvNormAct(c64, c128, 4, stride=2, **dd)),
            ("down2", ConvNormAct(c128, c256, 4, stride=2, **dd)),
            ("down3", ConvNormAct(c256, c512, 4, stride=2, **dd)),
            ("res", res_blocks(cfg.n_res_backbone, c512, **dd)),
        ]))

    def forward(self, image: Tensor) -> Tensor:
        return self.layers(image)


class VisibilityHead(nn.Module):
    """F_global → M_vis (B, 1, 240, 320), sigmoid probabilities, **1 = lit by the sun** (SPEC §2.5).

    R×n, three [nearest ×2, C(5, c → c/2)], C(7, → 1, no norm, no act), sigmoid.
    """

    def __init__(self, cfg: EstimatorNetConfig, in_channels: int, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        ch = cfg.channels
        c64, c128, c256 = ch(64), ch(128), ch(256)
        self.layers = nn.Sequential(OrderedDict([
            ("res", res_blocks(cfg.n_res_vis, in_channels, **dd)),
            ("up1", UpConvNormAct(in_channels, c256, **dd)),
            ("up2", UpConvNormAct(c256, c128, **dd)),
            ("up3", UpConvNormAct(c128, c64, **dd)),
            ("out", ConvNormAct(c64, 1, 7, norm="none", act="none", **dd)),
        ]))

    def forward(self, F_global: Tensor) -> Tensor:
        return torch.sigmoid(self.layers(F_global))


class CodeHead(nn.Module):
    """F_global → a global code (B, c_out): z_sky (16) or z_sun (45).

    C(3) R×1 at 30×40, C(3, s2) R×1 at 15×20, C(3, s2) R×1 at 8×10, C(3) R×1 (no norm), C(3, s2, no norm)
    at 4×5, C(3, → c_out, no norm, no act), global average pool.
    """

    def __init__(self, cfg: EstimatorNetConfig, in_channels: int, c_out: int, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        ch = cfg.channels
        c32, c64, c128, c256 = ch(32), ch(64), ch(128), ch(256)
        self.layers = nn.Sequential(OrderedDict([
            ("conv1", ConvNormAct(in_channels, c256, 3, **dd)),
            ("res1", res_blocks(1, c256, **dd)),
            ("conv2", ConvNormAct(c256, c128, 3, stride=2, **dd)),
            ("res2", res_blocks(1, c128, **dd)),
            ("conv3", ConvNormAct(c128, c128, 3, stride=2, **dd)),
            ("res3", res_blocks(1, c128, **dd)),
            ("conv4", ConvNormAct(c128, c64, 3, **dd)),
            ("res4", res_blocks(1, c64, norm="none", **dd)),
            ("conv5", ConvNormAct(c64, c32, 3, stride=2, norm="none", **dd)),
            ("conv6", ConvNormAct(c32, c_out, 3, norm="none", act="none", **dd)),
        ]))

    def forward(self, F_global: Tensor) -> Tensor:
        return self.layers(F_global).mean(dim=(2, 3))


class SunPositionHead(nn.Module):
    """F_global → sun_logits (B, 257): class 32·i + j for cell (i, j), 256 = no sun (SPEC §2.3).

    C(3) R×1 at 30×40, avg-pool 2, C(3) at 15×20, avg-pool 5 → 3×4, channel-major flatten, FC.
    Logits, no softmax (train with cross-entropy over the 257 classes).
    """

    def __init__(self, cfg: EstimatorNetConfig, in_channels: int, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        ch = cfg.channels
        c128, c256 = ch(128), ch(256)
        self.conv1 = ConvNormAct(in_channels, c256, 3, **dd)
        self.res1 = res_blocks(1, c256, **dd)
        self.conv2 = ConvNormAct(c256, c128, 3, **dd)
        pooled = (F_GLOBAL_H // 2 // 5) * (F_GLOBAL_W // 2 // 5)  # 3 × 4
        self.fc = nn.Linear(c128 * pooled, N_SUN_CLASSES, **dd)

    def forward(self, F_global: Tensor) -> Tensor:
        x = F.avg_pool2d(self.res1(self.conv1(F_global)), 2)
        x = F.avg_pool2d(self.conv2(x), 5)
        return self.fc(x.flatten(1))


class CompactSunPositionHead(nn.Module):
    """F_global → sun_logits (B, 257), the cheap alternative (``sun_head="compact"``).

    avg-pool 2 → 15×20, C(3, → ch(256)) GN ReLU, C(3, s2) GN ReLU → 8×10, C(3, → ch(128)) ReLU, flatten,
    dropout, FC. About 7× fewer FLOPs than :class:`SunPositionHead` (0.054 vs 0.37 GFLOP forward at ``small``);
    its FC sees an 8×10 map rather than 3×4, keeping more of the layout (where the lit and shadowed regions are)
    that the sun's azimuth depends on.
    """

    def __init__(self, cfg: EstimatorNetConfig, in_channels: int, dropout: float = 0.3, device=None,
                 dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        c32, c64 = cfg.channels(128), cfg.channels(256)  # (32, 64) at ``small``
        groups = 8 if c64 % 8 == 0 else 1
        self.layers = nn.Sequential(OrderedDict([
            ("pool", nn.AvgPool2d(2)),
            ("conv1", nn.Conv2d(in_channels, c64, 3, padding=1, **dd)),
            ("norm1", nn.GroupNorm(groups, c64, **dd)),
            ("act1", nn.ReLU(inplace=True)),
            ("conv2", nn.Conv2d(c64, c64, 3, stride=2, padding=1, **dd)),
            ("norm2", nn.GroupNorm(groups, c64, **dd)),
            ("act2", nn.ReLU(inplace=True)),
            ("conv3", nn.Conv2d(c64, c32, 3, padding=1, **dd)),
            ("act3", nn.ReLU(inplace=True)),
            ("flatten", nn.Flatten()),
            ("drop", nn.Dropout(dropout)),
        ]))
        h, w = (F_GLOBAL_H // 2 + 1) // 2, (F_GLOBAL_W // 2 + 1) // 2  # 8 × 10
        self.fc = nn.Linear(c32 * h * w, N_SUN_CLASSES, **dd)

    def forward(self, F_global: Tensor) -> Tensor:
        return self.fc(self.layers(F_global))


SUN_POSITION_HEADS = {"paper": SunPositionHead, "compact": CompactSunPositionHead}
"""Sun-position head class by ``EstimatorNetConfig.sun_head``."""


class LocalCodeMLP(nn.Module):
    """Patch features (*, 9·C') → z_local (*, 64): 1152 → 512 → 256 → 128 → 64 at ``paper`` width.

    LeakyReLU(0.1) after every layer but the last; the output has no activation, like E_local's code
    (the original's final LeakyReLU is dropped on purpose).
    """

    def __init__(self, cfg: EstimatorNetConfig, in_features: int, device=None, dtype=None) -> None:
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        ch = cfg.channels
        dims = [in_features, ch(512), ch(256), ch(128)]
        layers: list[nn.Module] = []
        for a, b in itertools.pairwise(dims):
            layers += [nn.Linear(a, b, **dd), nn.LeakyReLU(0.1, inplace=True)]
        layers.append(nn.Linear(dims[-1], Z_LOCAL, **dd))
        self.in_features = in_features
        self.layers = nn.Sequential(*layers)

    def forward(self, patches: Tensor) -> Tensor:
        return self.layers(patches)


@dataclass
class EstimatorOutput:
    """All estimates for a batch of images (see :meth:`EstimatorNet.forward`)."""

    M_vis: Tensor
    """(B, 1, 240, 320), 1 = lit."""
    z_sky: Tensor
    """(B, 16)."""
    z_sun: Tensor
    """(B, 45)."""
    sun_logits: Tensor
    """(B, 257), logits."""
    z_local: Tensor | None = None
    """(B, N, 64), or None when no pixels were given."""


class EstimatorNet(nn.Module):
    """The estimator: backbone and the heads for M_vis, z_sky, z_sun, the sun position and z_local.

    Submodules (``state_dict`` prefixes and the names of ``python -m model info``): ``backbone``,
    ``visibility_head``, ``sky_code_head``, ``sun_code_head``, ``sun_position_head``, ``local_feature``,
    ``local_code_head``; and, where ``cfg.sun_irradiance_head``, ``sun_irradiance_head`` (not in the paper). All
    keep PyTorch's default init (notes §1).
    """

    def __init__(self, cfg: EstimatorNetConfig, device=None, dtype=None, pretrained: bool = True) -> None:
        """``pretrained``: load the ImageNet weights of ``backbone="effnet_lite0"`` (never on the meta device)."""
        super().__init__()
        dd = {"device": device, "dtype": dtype}
        self.cfg = cfg
        if cfg.backbone == "sold":
            self.backbone: nn.Module = Backbone(cfg, **dd)
        elif cfg.backbone == "effnet_lite0":
            self.backbone = EffNetLite0Backbone(cfg, pretrained=pretrained, **dd)
        else:
            raise NotImplementedError(f"backbone {cfg.backbone!r}")
        c_global = self.backbone.out_channels
        self.visibility_head = VisibilityHead(cfg, c_global, **dd)
        self.sky_code_head = CodeHead(cfg, c_global, Z_SKY, **dd)
        self.sun_code_head = CodeHead(cfg, c_global, Z_SUN, **dd)
        self.sun_position_head = SUN_POSITION_HEADS[cfg.sun_head](cfg, c_global, **dd)
        if cfg.sun_irradiance_head:  # optional (not in the paper): registered only when configured
            self.sun_irradiance_head = CodeHead(cfg, c_global, 1, **dd)
        self.local_feature = LocalFeatureExtractor(cfg, **dd)
        c_local = self.local_feature.out_channels
        self.local_code_head = LocalCodeMLP(cfg, c_local * PATCH_SIZE**2, **dd)

    def forward_features(self, image: Tensor) -> Tensor:
        """Photo (B, 3, 240, 320), sRGB values in [0, 1] → F_global (B, ch(512), 30, 40). Once per image."""
        check_shape(image, ["B", 3, IMAGE_H, IMAGE_W], "image")
        return self.backbone(image)

    def visibility(self, F_global: Tensor) -> Tensor:
        """F_global → M_vis (B, 1, 240, 320) in [0, 1], 1 = lit by the sun."""
        return self.visibility_head(F_global)

    def global_codes(self, F_global: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """F_global → (z_sky (B, 16), z_sun (B, 45), sun_logits (B, 257)); logits, no softmax."""
        return self.sky_code_head(F_global), self.sun_code_head(F_global), self.sun_position_head(F_global)

    def sun_log_irradiance(self, F_global: Tensor) -> Tensor | None:
        """F_global → ln of the sun's irradiance (B,) (mean RGB, SPEC §2.5 units × sr), or None without the head."""
        if not self.cfg.sun_irradiance_head:
            return None
        return self.sun_irradiance_head(F_global)[:, 0]

    def local_features(self, F_global: Tensor) -> Tensor:
        """F_global → F_local (B, ch(128), 60, 80). Once per image, only when pixels are asked for."""
        return self.local_feature(F_global)

    def local_codes(self, F_local: Tensor, xy_net: Tensor) -> Tensor:
        """F_local (B, C', 60, 80) and positions xy_net (B, N, 2) → z_local (B, N, 64).

        ``xy_net``: x right, y down in the 320×240 grid, integer values at pixel centres (SPEC §2.4).
        The 3×3 patch is centred on the pixel's cell (see :func:`gather_patches`).
        """
        return self.local_code_head(gather_patches(F_local, xy_net))

    def forward(self, image: Tensor, xy_net: Tensor | None = None) -> EstimatorOutput:
        """Every estimate at once (training); the service calls the split methods instead."""
        F_global = self.forward_features(image)
        z_sky, z_sun, sun_logits = self.global_codes(F_global)
        z_local = None if xy_net is None else self.local_codes(self.local_features(F_global), xy_net)
        return EstimatorOutput(self.visibility(F_global), z_sky, z_sun, sun_logits, z_local)
