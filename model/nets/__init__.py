"""The networks (nn.Modules only, no I/O): groups 1–3 of SPEC §1, layer lists of reference notes §2.

Example:
    >>> from model.config import get_config
    >>> nets = build_networks(get_config("tiny"), device="meta")
    >>> list(nets)  # doctest: +NORMALIZE_WHITESPACE
    ['sky_encoder', 'sun_encoder', 'local_encoder', 'sky_decoder', 'sun_decoder', 'silhouette_decoder',
     'appearance_renderer', 'estimator']
"""

from __future__ import annotations

import torch
from torch import nn

from model.config import Z_SKY, Z_SUN, UrbanLightConfig
from model.nets.estimator_net import EstimatorNet, EstimatorOutput, gather_patches, pixel_cells
from model.nets.global_ae import GlobalEncoder, SkyDecoder, SkyEncoder, SunDecoder, SunEncoder, sky_decoder, sun_decoder
from model.nets.hourglass import LocalFeatureExtractor
from model.nets.local_ae import (LocalEncoder, LocalRenderer, SilhouetteDecoder, appearance_renderer,
                                 silhouette_decoder)

__all__ = [
    "ESTIMATOR_PARTS",
    "OPTIONAL_ESTIMATOR_PARTS",
    "NETWORK_NAMES",
    "EstimatorNet",
    "EstimatorOutput",
    "GlobalEncoder",
    "LocalEncoder",
    "LocalFeatureExtractor",
    "LocalRenderer",
    "SilhouetteDecoder",
    "SkyDecoder",
    "SkyEncoder",
    "SunDecoder",
    "SunEncoder",
    "build_info_encoders",
    "build_networks",
    "gather_patches",
    "pixel_cells",
]

NETWORK_NAMES = (
    "sky_encoder", "sun_encoder", "local_encoder", "sky_decoder", "sun_decoder", "silhouette_decoder",
    "appearance_renderer", "estimator",
)
"""Keys of :func:`build_networks` (and of a checkpoint's ``state_dicts``, SPEC §6)."""

ESTIMATOR_PARTS = (
    "backbone", "visibility_head", "sky_code_head", "sun_code_head", "sun_position_head", "local_feature",
    "local_code_head",
)
"""Submodule names of :class:`EstimatorNet`."""

OPTIONAL_ESTIMATOR_PARTS = ("sun_irradiance_head",)
"""Submodules of :class:`EstimatorNet` that exist only when its config asks for them."""


def build_networks(
    cfg: UrbanLightConfig, device: torch.device | str | None = None, dtype: torch.dtype | None = None
) -> dict[str, nn.Module]:
    """All networks of a model, by the names of :data:`NETWORK_NAMES`, freshly initialised.

    The decoders follow their group's ``decoder`` field ("paper" or "sphere"). Use ``device="meta"`` to count
    parameters without allocating. Seed with ``torch.manual_seed``
    beforehand for reproducible weights.
    """
    if not isinstance(cfg, UrbanLightConfig):
        raise TypeError(f"expected an UrbanLightConfig, got {type(cfg).__name__}")
    dd = {"device": device, "dtype": dtype}
    g, loc = cfg.global_ae, cfg.local_ae
    return {
        "sky_encoder": SkyEncoder(g, **dd),
        "sun_encoder": SunEncoder(g, **dd),
        "local_encoder": LocalEncoder(loc, **dd),
        "sky_decoder": sky_decoder(g, **dd),
        "sun_decoder": sun_decoder(g, **dd),
        "silhouette_decoder": silhouette_decoder(loc, **dd),
        "appearance_renderer": appearance_renderer(loc, **dd),
        "estimator": EstimatorNet(cfg.estimator, **dd),
    }


def build_info_encoders(
    cfg: UrbanLightConfig, device: torch.device | str | None = None, dtype: torch.dtype | None = None
) -> dict[str, nn.Module]:
    """The auxiliary info encoders E'_sky, E'_sun of stage-1 training (reference notes §4.1).

    Same architecture as E_sky / E_sun; they read the detached decoder outputs and are not shipped.
    """
    if not isinstance(cfg, UrbanLightConfig):
        raise TypeError(f"expected an UrbanLightConfig, got {type(cfg).__name__}")
    dd = {"device": device, "dtype": dtype}
    return {
        "sky_info_encoder": GlobalEncoder(cfg.global_ae, Z_SKY, **dd),
        "sun_info_encoder": GlobalEncoder(cfg.global_ae, Z_SUN, **dd),
    }
