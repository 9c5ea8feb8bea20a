"""Mapping facade outputs to response schemas (shared by the estimate and render routers)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from model import DomeParts, LightingModel
from model.errors import InputError
from model.imaging import NET_H, NET_W, FittedImage
from model.lighting.sh import dir_to_threejs, project_sh, sh_to_threejs
from service.encoding import b64, exr_of, floats
from service.previews import panorama_png, sphere_png
from service.schemas import ModelIdentity, PixelPreviews, SHOut, SunLight

__all__ = ["RENDER_CHUNK", "response_bytes", "check_response_size", "identity", "wrap_deg", "in_view", "sun_light_out", "sh_outs", "previews_out", "exr_b64",
           "render_panoramas", "repeat_dome"]

RENDER_CHUNK = 64
"""Local panoramas are decoded in batches of this many pixels (bounds peak memory)."""


def _b64_len(raw: int) -> int:
    return 4 * -(-raw // 3)


_EXR_OVERHEAD = 2048
"""Header and chunk table of one EXR file (bytes, generous); ZIP never grows a block: it stores it raw instead."""
_PNG_OVERHEAD = 512


def _exr_json(w: int, h: int, half: bool) -> int:
    return _b64_len(w * h * 3 * (2 if half else 4) + _EXR_OVERHEAD) + 32


def _png_json(w: int, h: int, channels: int) -> int:
    return _b64_len(h * (w * channels + 1) + _PNG_OVERHEAD) + 32


_FLOAT_JSON = 26
"""Characters of one float in the JSON answer, at most (repr of a float64 plus a separator)."""
_BASE = 16_384
"""The answer without any pixel, panorama or preview: identity, image info, codes, sun, timings (generous)."""
_PIXEL = 64 * _FLOAT_JSON + 512
_SH = 54 * _FLOAT_JSON + 128
_PREVIEWS = _png_json(128, 64, 3) + _png_json(64, 64, 4)


def response_bytes(n: int, outputs: set[str], half: bool) -> int:
    """An upper bound on the size of a JSON answer with ``n`` pixels (estimate) or local codes (render) and these
    outputs (names of either endpoint; ``local`` and ``global`` as in /v1/estimate)."""
    per = 0
    if "local" in outputs or {"panoramas", "sh", "previews"} & outputs:
        per += _PIXEL
    if "panoramas" in outputs:
        per += _exr_json(128, 64, half)
    if "sh" in outputs:
        per += _SH
    if "previews" in outputs:
        per += _PREVIEWS
    once = _BASE
    if "sky_dome" in outputs:
        once += _exr_json(128, 32, half)
    if "previews" in outputs:
        once += _png_json(128, 32, 3)
    if "visibility" in outputs:
        once += _png_json(NET_W, NET_H, 1)
    return once + n * per


def check_response_size(n: int, outputs: set[str], half: bool, limit: int, what: str) -> None:
    """InputError when the answer could exceed ``limit`` bytes (``max_response_bytes``), before any work."""
    size = response_bytes(n, outputs, half)
    if size > limit:
        per = response_bytes(1, outputs, half) - response_bytes(0, outputs, half)
        most = max(0, (limit - response_bytes(0, outputs, half)) // per) if per else 0
        raise InputError(
            f"{what}: {n} with outputs {sorted(outputs)} would make an answer of up to {size} bytes, above the "
            f"limit of {limit} bytes (max_response_bytes); ask for at most {most}, for fewer outputs (panoramas and "
            "previews are the large ones), or for encoding exr-half")


def identity(m: LightingModel, quality: str) -> ModelIdentity:
    i = m.identity
    return ModelIdentity(name=str(i["name"]), preset=str(i["preset"]), version=str(i["version"]), sha256=i["sha256"],
                         random_weights=bool(i.get("random_weights", False)), quality=quality,
                         precision=i.get("precision"), local_decoder=i.get("local_decoder"),
                         visibility=i.get("visibility"), input_size=i.get("input_size"), note=i.get("note"))


def wrap_deg(a: float) -> float:
    """Wrap degrees to (-180, 180].

    Example:
        >>> [wrap_deg(v) for v in (-180.0, 190.0, 540.0, -90.0)]
        [180.0, -170.0, 180.0, -90.0]
    """
    w = math.fmod(a + 180.0, 360.0)
    if w < 0:
        w += 360.0
    w -= 180.0
    return 180.0 if w <= -180.0 else w


def in_view(fitted: FittedImage, xy_img: Tensor) -> list[bool]:
    """Whether each upload position lies in the part of the image the network sees.

    False only with fit="crop" for points outside the crop, which ``FittedImage.to_net`` clamps to the border.
    Mirrors the mapping of ``FittedImage`` (x_net = (x + 0.5 - offset_x) * scale_x - 0.5, likewise y).
    """
    x = (xy_img[:, 0].double() + 0.5 - fitted.offset_x) * fitted.scale_x - 0.5
    y = (xy_img[:, 1].double() + 0.5 - fitted.offset_y) * fitted.scale_y - 0.5
    eps = 1e-6
    ok = (x >= -0.5 - eps) & (x <= NET_W - 0.5 + eps) & (y >= -0.5 - eps) & (y <= NET_H - 0.5 + eps)
    return ok.tolist()


def exr_b64(P: Tensor, half: bool) -> str:
    return b64(exr_of(P, half=half))


def sun_light_out(sun_dir: Tensor, irradiance: Tensor) -> SunLight:
    """sun_dir (3,) toward the sun, irradiance (3,) RGB."""
    return SunLight(direction=floats(sun_dir), direction_threejs=floats(dir_to_threejs(sun_dir)),
                    irradiance_rgb=floats(irradiance.clamp_min(0.0)))


def sh_outs(P: Tensor) -> list[SHOut]:
    """Order-2 SH of panoramas (N, 3, H, 128) in our frame and three.js's."""
    L = project_sh(P.double())
    T = sh_to_threejs(L)
    return [SHOut(coefficients=floats(L[i]), threejs=floats(T[i].reshape(-1))) for i in range(P.shape[0])]


def previews_out(P: Tensor) -> list[PixelPreviews]:
    """Tone-mapped panorama and relit diffuse sphere PNGs of (N, 3, H, 128) panoramas."""
    return [PixelPreviews(panorama_png=b64(panorama_png(P[i])), sphere_png=b64(sphere_png(P[i])))
            for i in range(P.shape[0])]


def repeat_dome(dome: DomeParts, n: int) -> DomeParts:
    """A one-image dome repeated for n pixels."""
    def rep(t: Tensor) -> Tensor:
        return t[:1].expand(n, *t.shape[1:]).contiguous()

    return DomeParts(P_sky=rep(dome.P_sky), P_sun=rep(dome.P_sun), M_sun=rep(dome.M_sun), P_global=rep(dome.P_global))


def render_panoramas(m: LightingModel, z_local: Tensor, z_sky: Tensor, z_sun: Tensor, sun_dir: Tensor | None,
                     has_sun: bool, sun_on: Tensor, dome: DomeParts) -> Tensor:
    """Local panoramas of one image's pixels from codes (``/v1/render``), in chunks.

    Args:
        z_local: (N, 64).  z_sky: (1, 16).  z_sun: (1, 45).  sun_dir: (1, 3) toward the sun or None.
        has_sun: whether the scene has a sun.  sun_on: (N,) the sun's weight per pixel: bool (True = the whole
            sun, False = none: a shadowed point) or the fraction of the sun kept, float in [0, 1] (SPEC §2.3).
        dome: the image's decoded dome (batch 1).

    Returns:
        (N, 3, 64, 128) linear HDR.
    """
    N = z_local.shape[0]
    out = []
    for s in range(0, N, RENDER_CHUNK):
        n = min(RENDER_CHUNK, N - s)
        d = None if sun_dir is None else sun_dir[:1].expand(n, 3).contiguous()
        P, _ = m.render_local(z_local[s:s + n], z_sky[:1].expand(n, -1).contiguous(),
                              z_sun[:1].expand(n, -1).contiguous(), d,
                              torch.full((n,), bool(has_sun), dtype=torch.bool), sun_on[s:s + n],
                              dome=repeat_dome(dome, n))
        out.append(P)
    return torch.cat(out) if out else torch.zeros(0, 3, 64, 128)

