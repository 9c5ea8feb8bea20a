"""Model facts without weights: exact parameter counts and forward GFLOPs per preset (SPEC §5).

Everything is built on the ``meta`` device, so even ``paper`` costs no memory and no compute.

FLOP convention: one multiply-accumulate = 2 FLOPs; counted by ``torch.utils.flop_counter.FlopCounterMode``,
i.e. convolutions, transposed convolutions and matrix products (linear layers) only; norms, activations,
pooling, interpolation, concatenation and the patch gather are not counted (they are a few percent).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from model.config import IMAGE_H, IMAGE_W, PANO_H, PANO_W, Z_SKY, Z_SUN, UrbanLightConfig, get_config
from model.nets import ESTIMATOR_PARTS, NETWORK_NAMES, OPTIONAL_ESTIMATOR_PARTS, build_networks

__all__ = ["INFERENCE_NAMES", "PARAM_NAMES", "gflops", "model_info", "param_counts"]

PARAM_NAMES = tuple(n for n in NETWORK_NAMES if n != "estimator") + ESTIMATOR_PARTS
"""The 14 networks counted by :func:`param_counts`, in a fixed order."""
INFERENCE_NAMES = ("sky_decoder", "sun_decoder", "silhouette_decoder", "appearance_renderer") + ESTIMATOR_PARTS
"""What estimation runs: the estimator and the frozen decoders (not the encoders of stages 1–2)."""


def _resolve(preset: str | UrbanLightConfig) -> UrbanLightConfig:
    return preset if isinstance(preset, UrbanLightConfig) else get_config(preset)


def _numel(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())


def param_counts(preset: str | UrbanLightConfig) -> dict[str, int]:
    """Exact parameter count of each of the 14 networks (:data:`PARAM_NAMES`) of a preset or config, then of the
    optional heads the config has (``sun_irradiance_head``).

    Example:
        >>> param_counts("paper")["sun_position_head"]
        3050113
    """
    nets = build_networks(_resolve(preset), device="meta")
    est = nets.pop("estimator")
    counts = {name: _numel(m) for name, m in nets.items()}
    extra = tuple(n for n in OPTIONAL_ESTIMATOR_PARTS if hasattr(est, n))
    counts.update({name: _numel(getattr(est, name)) for name in ESTIMATOR_PARTS + extra})
    return {name: counts[name] for name in PARAM_NAMES + extra}


def _flops(fn) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops()


@torch.no_grad()
def gflops(preset: str | UrbanLightConfig) -> dict[str, float]:
    """Forward GFLOPs (1 MAC = 2 FLOPs, see the module docstring) of one image at batch 1.

    Returns:
        ``global``: backbone + M_vis head + z_sky, z_sun and sun-position heads + hourglass (F_local),
        i.e. everything computed once per image; ``per_pixel``: one pixel's local MLP + R_app + D_sil.
    """
    nets = build_networks(_resolve(preset), device="meta")
    est = nets["estimator"]
    meta = {"device": "meta"}
    image = torch.empty(1, 3, IMAGE_H, IMAGE_W, **meta)
    feats: dict[str, torch.Tensor] = {}

    def once_per_image() -> None:
        F_global = est.forward_features(image)
        est.visibility(F_global)
        est.global_codes(F_global)
        est.sun_log_irradiance(F_global)
        feats["F_local"] = est.local_features(F_global)

    def per_pixel() -> None:
        z_local = est.local_codes(feats["F_local"], torch.zeros(1, 1, 2, **meta))[:, 0]
        z_sky, z_sun = torch.empty(1, Z_SKY, **meta), torch.empty(1, Z_SUN, **meta)
        nets["appearance_renderer"](z_local, z_sky, z_sun, torch.empty(1, 1, PANO_H, PANO_W, **meta))
        nets["silhouette_decoder"](z_local)

    g = _flops(once_per_image)
    p = _flops(per_pixel)
    return {"global": g / 1e9, "per_pixel": p / 1e9}


def model_info(preset: str) -> dict:
    """What ``python -m model info`` prints: preset, params per network, totals, GFLOPs."""
    params = param_counts(preset)
    flops = gflops(preset)
    return {
        "preset": preset,
        "params": params,
        "total": sum(params.values()),
        "total_inference": sum(params[n] for n in INFERENCE_NAMES),
        "gflops": {k: round(v, 4) for k, v in flops.items()},
    }
