"""Every request and response model of the HTTP API (field names are the contract of issue 5).

Conventions (SPEC §2): lighting frame x = camera right, y = camera forward (horizontal), z = up; azimuth 0 ahead,
+90° to the right, reported in (−180°, 180°]; a sun ``direction`` is the unit vector from the scene toward the sun.
HDR values are linear radiance relative to the photo's exposure (1.0 = the photo's white point). Pixel positions
are in the uploaded image's pixel coordinates, integers at pixel centres, valid range ``−0.5 ≤ x ≤ W − 0.5``,
``−0.5 ≤ y ≤ H − 0.5``. Panoramas are equirectangular OpenEXR (float32 R, G, B, ZIP), base64 in JSON:
local 128×64 (full sphere), sky dome 128×32 (upper hemisphere), row 0 at the zenith, camera-forward at the centre.
"""

from __future__ import annotations

import datetime as dt
from typing import Annotated, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, WithJsonSchema

from model.config import Z_LOCAL, Z_SKY, Z_SUN
from model import SUN_IRRADIANCE_MAX
from service.encoding import excerpt

__all__ = [
    "FiniteFloat", "Encoding", "FitMethod", "EstimateOutput", "RenderOutput", "ESTIMATE_OUTPUTS", "RENDER_OUTPUTS",
    "split_outputs", "ErrorResponse",
    "ModelIdentity", "FitInfo", "ImageInfo", "SunCandidate", "SunOut", "GlobalOut", "SunLight", "SHOut",
    "PixelPreviews", "PixelOut", "VisibilityOut", "EstimateResponse", "SunPosition", "RenderRequest",
    "RenderSun", "RenderResponse", "QualityModeInfo", "ModelCardResponse", "Limits", "HealthResponse",
    "InferenceStatus",
]

def _kind(v) -> str:
    """A JSON value's kind in words (error messages name no Python type)."""
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, (int, float)):
        return "a number"
    if isinstance(v, (str, bytes)):
        return "a string"
    if isinstance(v, (list, tuple)):
        return "a list"
    if isinstance(v, dict):
        return "an object"
    return "null" if v is None else "another value"


def _not_of(kinds: tuple[type, ...], what: str):
    """A before-validator refusing values pydantic's lax mode would coerce (true -> 1.0, "2" -> 2.0, 0 -> false,
    a number -> a datetime): the JSON schema says which type a field takes, and a request of another is a 422."""
    def check(v):
        if isinstance(v, kinds):
            raise ValueError(f"expected {what}, got {_kind(v)} {excerpt(v)}")
        return v
    return BeforeValidator(check)


FiniteFloat = Annotated[float, _not_of((bool, str, bytes), "a number"), Field(allow_inf_nan=False)]
"""A float that must be a JSON number (not a boolean or a string) and finite (NaN and ±inf are a 422)."""
def _only_bool(v):
    if not isinstance(v, bool):
        raise ValueError(f"expected true or false, got {_kind(v)} {excerpt(v)}")
    return v


def split_outputs(v):
    """``outputs`` as a list of names or one comma-separated string ("sky_dome, sh"); one that names nothing
    (",,,", "", []) is refused."""
    if isinstance(v, str):
        v = [p.strip() for p in v.split(",") if p.strip()]
    if isinstance(v, (list, tuple)) and not v:
        raise ValueError("names no output; give at least one name, as a list or comma-separated")
    return v


JsonBool = Annotated[bool, BeforeValidator(_only_bool)]
"""A boolean that must be a JSON boolean (lax mode would take 0, 1, "yes", "off")."""
JsonDatetime = Annotated[dt.datetime, _not_of((bool, int, float), "an ISO 8601 date-time string")]
Encoding = Literal["exr", "exr-half"]
"""Panorama encoding in JSON: base64 OpenEXR, float32 ("exr", exact) or float16 clamped to ±65504 ("exr-half")."""
FitMethod = Literal["resize", "crop", "pad"]
"""How a non-4:3 image is fitted to 320×240: stretch (default), centre-crop, or letterbox with grey."""
EstimateOutput = Literal["global", "local", "visibility", "sh", "previews", "sky_dome", "panoramas"]
RenderOutput = Literal["sky_dome", "panoramas", "sh", "previews", "sun_light"]
ESTIMATE_OUTPUTS: tuple[str, ...] = ("global", "local", "visibility", "sh", "previews", "sky_dome", "panoramas")
RENDER_OUTPUTS: tuple[str, ...] = ("sky_dome", "panoramas", "sh", "previews", "sun_light")

_strict = ConfigDict(extra="forbid")


class ErrorResponse(BaseModel):
    """Body of every 4xx/5xx answer."""

    error: str = Field(description="Short machine-readable kind: invalid_input, invalid_request, body_too_large, "
                                   "overloaded, not_acceptable, not_found, internal, ...")
    detail: str | list = Field(description="What is wrong, naming the field or point.")
    errors: list[dict] | None = Field(None, description="Request validation errors: [{loc, msg, type}, ...].")


class ModelIdentity(BaseModel):
    name: str
    preset: str
    version: str
    sha256: str | None = Field(description="sha256 of the checkpoint file; null for random weights.")
    random_weights: bool = False
    quality: str = Field(description="The quality mode that served the request.")
    precision: str | None = Field(None, description="fp32 or bf16: the precision the mode ran in on this machine.")
    local_decoder: str | None = Field(None, description="How local panoramas were decoded: 'renderer' (D_sil + "
                                                        "R_app) or 'sh_head' (the Ours_SH add-on, order-5 SH).")
    visibility: str | None = Field(None, description="Sun visibility at pixels: 'map' (full map), 'pixels' or "
                                                     "'pixels_proxy' (windows around the pixels).")
    input_size: list[int] | None = Field(None, description="[H, W] the photo was resized to for the backbone.")
    sun_mirror: bool | None = Field(None, description="Whether the sun distribution was averaged with the mirrored "
                                                      "photo's (a second backbone pass; the best mode).")
    note: str | None = Field(None, description="A fallback the mode took (e.g. the SH add-on is not installed).")


class FitInfo(BaseModel):
    """How the upload was fitted to the 320×240 network grid (SPEC §2.4)."""

    method: FitMethod
    net_width: int
    net_height: int
    scale_x: float
    scale_y: float
    offset_x: float
    offset_y: float
    formula: str


class ImageInfo(BaseModel):
    width: int
    height: int
    sha256: str
    fit: FitInfo
    feature_cache: Literal["hit", "miss"] = Field(description="Whether the per-image features came from the cache.")


class SunCandidate(BaseModel):
    azimuth_deg: float
    elevation_deg: float
    probability: float


class SunOut(BaseModel):
    azimuth_deg: float = Field(description="In (−180, 180]: the direction of the probability-weighted mean of the "
                                           "256 cell centres (continuous, below the 11.25° cell size; between the "
                                           "candidates when top_k is spread).")
    elevation_deg: float
    direction: list[float] = Field(description="Unit vector toward the sun, lighting frame (SPEC §2.3).")
    top_k: list[SunCandidate] = Field(description="Most probable cells of the 8×32 grid (cell centres).")


class GlobalOut(BaseModel):
    sky_code: list[float] = Field(description=f"z_sky, {Z_SKY} floats.")
    sun_code: list[float] = Field(description=f"z_sun, {Z_SUN} floats.")
    sun_irradiance: float | None = Field(
        None, description="The sun's irradiance (mean RGB, radiance units x sr, relative to the photo's exposure) "
                          "from the explicit irradiance head; the decoded sun carries it. Pass it to /v1/render to "
                          "keep the sun's brightness where you move it. Null without a sun, or for weights without "
                          "the head (the brightness then lives in sun_code).")
    no_sun_probability: float
    sun: SunOut | None = Field(description="Null when the model finds no sun (overcast, hidden or set).")
    sky_dome_exr: str | None = Field(None, description="128×32 sky dome, base64 EXR (output 'sky_dome').")
    sky_dome_png: str | None = Field(None, description="Tone-mapped dome preview, base64 PNG (output 'previews').")


class SunLight(BaseModel):
    """The sun as an engine-ready directional light (it shines along −direction)."""

    direction: list[float] = Field(description="Unit vector toward the sun, lighting frame.")
    direction_threejs: list[float] = Field(description="The same direction in three.js's world frame (x, z, −y).")
    irradiance_rgb: list[float] = Field(description="Irradiance at normal incidence, integrated from the decoded sun.")


class SHOut(BaseModel):
    """Order-2 SH of a panorama's radiance (model/lighting/sh.py)."""

    coefficients: list[list[float]] = Field(
        description="9×3, row = basis k = l(l+1)+m in our frame, column = RGB; L_k = ∫ L Y_k dω with the "
                    "orthonormal real basis 0.282095 | 0.488603·(y, z, x) | 1.092548·xy, 1.092548·yz, "
                    "0.315392·(3z²−1), 1.092548·xz, 0.546274·(x²−y²), no Condon–Shortley phase.")
    threejs: list[float] = Field(
        description="27 floats: the same light in three.js's frame (X, Y, Z) = (x, z, −y) and SphericalHarmonics3 "
                    "convention; pass to SphericalHarmonics3.fromArray / LightProbe as is.")


class PixelPreviews(BaseModel):
    panorama_png: str = Field(description="Tone-mapped local panorama, base64 PNG 128×64.")
    sphere_png: str = Field(description="White diffuse sphere lit by the panorama, seen by the photo's camera, "
                                        "base64 RGBA PNG.")


class PixelOut(BaseModel):
    x: float
    y: float
    x_net: float = Field(description="Position on the 320×240 network grid.")
    y_net: float
    in_view: bool = Field(True, description="False: outside the centre crop (fit=crop); the point was moved to the "
                                            "crop's nearest border, so its lighting is that of the border point.")
    sun_visibility: float = Field(description="0..1, 1 = lit by the sun.")
    visibility_class: Literal["lit", "shadowed", "uncertain"]
    local_code: list[float] = Field(description=f"z_local, {Z_LOCAL} floats.")
    panorama_exr: str | None = Field(None, description="128×64 local panorama, base64 EXR (output 'panoramas').")
    sh: SHOut | None = None
    previews: PixelPreviews | None = None


class VisibilityOut(BaseModel):
    width: int
    height: int
    png: str = Field(description="M_vis on the network grid as 8-bit grey PNG (255 = lit), base64; map to the "
                                 "upload with image.fit.")


class EstimateResponse(BaseModel):
    model_config = ConfigDict(populate_by_name=True)

    model: ModelIdentity
    image: ImageInfo
    global_: GlobalOut | None = Field(None, alias="global")
    sun_light: SunLight | None = Field(None, description="Null without a sun or without output 'global'.")
    pixels: list[PixelOut] | None = Field(None, description="Null without output 'local'.")
    visibility: VisibilityOut | None = None
    timing_ms: dict[str, float]


class SunPosition(BaseModel):
    model_config = _strict

    azimuth_deg: FiniteFloat = Field(description="Any finite value; wrapped to (−180, 180].")
    elevation_deg: FiniteFloat = Field(ge=-90.0, le=90.0, description="−90..90; below 0 the sun is set (no sun).")


class RenderRequest(BaseModel):
    """Stateless edit: decode codes under a sun position of your choice."""

    model_config = _strict

    sky_code: list[FiniteFloat] = Field(min_length=Z_SKY, max_length=Z_SKY)
    sun_code: list[FiniteFloat] = Field(min_length=Z_SUN, max_length=Z_SUN)
    sun_irradiance: FiniteFloat | None = Field(
        None, ge=0.0, le=SUN_IRRADIANCE_MAX,
        description="The sun's irradiance (mean RGB, radiance units x sr): the decoded sun is scaled to it wherever "
                    "it is placed (e.g. /v1/estimate's global.sun_irradiance, or your own value to dim or brighten "
                    "it). Null: as sun_code decodes at this position.")
    sun: SunPosition | None = Field(None, description="Null = no sun. Give either 'sun' or 'datetime' (+ place).")
    datetime: JsonDatetime | None = Field(None, description="Timezone-aware ISO 8601; the sun from pvlib.")
    latitude: FiniteFloat | None = Field(None, ge=-90.0, le=90.0)
    longitude: FiniteFloat | None = Field(None, ge=-180.0, le=180.0)
    heading_deg: FiniteFloat | None = Field(None, description="Compass bearing of camera-forward, 0 = N, 90 = E.")
    local_codes: list[Annotated[list[FiniteFloat], Field(min_length=Z_LOCAL, max_length=Z_LOCAL)]] | None = None
    sun_visible: list[JsonBool] | None = Field(None, description="Per local code; false drops the direct sun "
                                                             "(a shadowed point). Default: all true.")
    sun_weight: list[Annotated[FiniteFloat, Field(ge=0.0, le=1.0)]] | None = Field(
        None, description="Per local code, the fraction of the direct sun kept, 0..1 (1 = sun_visible true, "
                          "0 = false; between: a partly shaded point); instead of sun_visible.")
    outputs: Annotated[list[RenderOutput], BeforeValidator(split_outputs),
                       WithJsonSchema({"anyOf": [{"type": "array", "minItems": 1,
                                                  "items": {"enum": list(RENDER_OUTPUTS), "type": "string"}},
                                                 {"type": "string", "pattern": r".*[A-Za-z].*"}],
                                       "title": "Outputs"})] = Field(
        default_factory=lambda: ["sky_dome", "panoramas", "sun_light"],
        description="A list of names or one comma-separated string (\"sky_dome,sh\"): sky_dome, panoramas, sh, "
                    "previews, sun_light; one that names nothing is a 422.")
    encoding: Encoding = "exr"
    quality: str | None = None


class RenderSun(BaseModel):
    azimuth_deg: float
    elevation_deg: float
    direction: list[float]
    above_horizon: bool = Field(description="False: the sun is set and is not drawn.")
    source: Literal["request", "datetime"]


class RenderResponse(BaseModel):
    model: ModelIdentity
    sun: RenderSun | None
    sky_dome_exr: str | None = None
    panoramas_exr: list[str] | None = None
    sh: list[SHOut] | None = None
    sky_dome_png: str | None = None
    previews: list[PixelPreviews] | None = None
    sun_light: SunLight | None = None
    timing_ms: dict[str, float]


class Limits(BaseModel):
    """The limits of this server (settings ``URBANLIGHT_*``, service/settings.py)."""

    max_body_bytes: int
    max_image_pixels: int
    max_aspect_ratio: float = Field(description="Longest over shortest side of an upload (else 422).")
    max_pixels_per_request: int
    max_response_bytes: int = Field(description="Largest answer, estimated from the pixels and outputs asked for "
                                                "before any work (else 422).")
    max_concurrency: int
    queue_size: int
    header_timeout_s: float = Field(description="Request line and headers within this (else 408, closed).")
    body_timeout_s: float = Field(description="The whole body within this of the headers (else 408, closed).")
    keep_alive_timeout_s: float = Field(description="An idle keep-alive connection is closed after this.")
    max_header_bytes: int = Field(description="Request line plus headers (else 400, closed).")


class QualityModeInfo(BaseModel):
    """One quality mode (model/modes.py): what it trades."""

    name: str
    description: str
    default: bool = Field(description="Requests without 'quality' use this mode.")
    loaded: bool = Field(description="Whether the mode has served a request yet (modes load lazily).")
    source: str = Field(description="'weights' (the service's checkpoint, shared by the built-in modes) or the "
                                    "extra mode's checkpoint.")
    precision: str = Field(description="fp32 or bf16 as chosen for this machine.")
    local_decoder: str = Field(description="'renderer', 'sh' (SH add-on head, renderer without it) or, once "
                                           "loaded, what it uses: 'renderer' | 'sh_head'.")
    visibility: str
    input_size: list[int]
    compile: bool
    sun_mirror: bool = Field(False, description="The sun distribution averaged with the mirrored photo's.")
    note: str | None = None


class ModelCardResponse(BaseModel):
    model: ModelIdentity
    qualities: list[str]
    modes: list[QualityModeInfo] = Field(default_factory=list, description="The quality modes with what they do.")
    parameters: int
    card: dict
    limits: Limits


class InferenceStatus(BaseModel):
    running: int
    waiting: int
    capacity: int
    cached_images: int


class HealthResponse(BaseModel):
    status: Literal["ok"]
    models: list[str]
    inference: InferenceStatus
