"""POST /v1/render: stateless lighting edits (decode codes under a sun position of your choice)."""

from __future__ import annotations

import math
import time
from typing import Annotated

import torch
from fastapi import APIRouter, Header, HTTPException

from model.errors import InputError
from model.lighting.frame import elaz_to_dir
from service.deps import EngineDep
from service.encoding import exr_response, EXR_MEDIA_TYPE, b64, finite, floats, wants_exr
from service.outputs import (check_response_size, exr_b64, identity, previews_out, render_panoramas, sh_outs,
                             sun_light_out, wrap_deg)
from service.previews import panorama_png
from service.schemas import RenderRequest, RenderResponse, RenderSun

__all__ = ["router", "resolve_sun", "solar_position"]

router = APIRouter(prefix="/v1", tags=["edits"])


def solar_position(when, latitude: float, longitude: float) -> tuple[float, float]:
    """(apparent elevation, azimuth clockwise from north) in degrees of the sun, from pvlib (NREL SPA)."""
    import pandas as pd
    import pvlib

    sp = pvlib.solarposition.get_solarposition(pd.DatetimeIndex([when]), latitude, longitude)
    return float(sp["apparent_elevation"].iloc[0]), float(sp["azimuth"].iloc[0])


def resolve_sun(req: RenderRequest) -> RenderSun | None:
    """The requested sun in the lighting frame: explicit ``sun``, or ``datetime`` + place + heading (SPEC §2.3)."""
    place = {"latitude": req.latitude, "longitude": req.longitude, "heading_deg": req.heading_deg}
    if req.datetime is not None:
        if "sun" in req.model_fields_set:
            raise InputError("sun: give either 'sun' or 'datetime' (with latitude, longitude, heading_deg), not both")
        missing = [k for k, v in place.items() if v is None]
        if missing:
            raise InputError(f"datetime: also needs {missing} (heading_deg = compass bearing of camera-forward)")
        if req.datetime.tzinfo is None or req.datetime.utcoffset() is None:
            raise InputError("datetime: needs a timezone (e.g. 2024-06-21T12:00:00+02:00 or ...Z)")
        el, az_solar = solar_position(req.datetime, req.latitude, req.longitude)
        if not (math.isfinite(el) and math.isfinite(az_solar)):
            raise InputError("datetime: the solar position could not be computed for this time and place")
        el_deg, az_deg, source = el, wrap_deg(az_solar - req.heading_deg), "datetime"
    else:
        if "sun" not in req.model_fields_set:
            raise InputError("sun: required ({azimuth_deg, elevation_deg} or null for no sun), or give 'datetime'")
        given = [k for k, v in place.items() if v is not None]
        if given:
            raise InputError(f"{given}: only used with 'datetime'")
        if req.sun is None:
            return None
        el_deg, az_deg, source = req.sun.elevation_deg, wrap_deg(req.sun.azimuth_deg), "request"
    d = elaz_to_dir(torch.tensor(math.radians(el_deg), dtype=torch.float64),
                    torch.tensor(math.radians(az_deg), dtype=torch.float64)).float()
    return RenderSun(azimuth_deg=finite(az_deg), elevation_deg=finite(el_deg), direction=floats(d),
                     above_horizon=el_deg >= 0.0, source=source)


@router.post("/render", response_model=RenderResponse,
             responses={200: {"content": {EXR_MEDIA_TYPE: {}},
                              "description": "JSON, or with Accept: image/x-exr the single panorama as an EXR file "
                                             "(the one local code's panorama, or the sky dome without local codes)."},
                        406: {"description": "image/x-exr asked for more than one panorama"}})
def render(req: RenderRequest, engine: EngineDep, accept: Annotated[str | None, Header()] = None):
    """Decode ``sky_code`` + ``sun_code`` (from any image) under a new sun, optionally with local codes.

    Moving the sun: same codes, new ``sun``. Swapping skies: another image's ``sky_code``. ``sun: null`` (or a sun
    below the horizon) renders without a sun. With ``datetime`` + ``latitude`` + ``longitude`` + ``heading_deg``,
    ``az = az_solar - heading`` wrapped to (-180, 180] (SPEC §2.3).
    """
    t_start = time.perf_counter()
    timing: dict[str, float] = {}
    settings = engine.settings
    q, m = engine.model(req.quality)
    sun = resolve_sun(req)
    codes = req.local_codes or []
    N = len(codes)
    if N > settings.max_pixels_per_request:
        raise InputError(f"local_codes: {N} codes exceed the limit of {settings.max_pixels_per_request} per request")
    if req.sun_visible is not None and len(req.sun_visible) != N:
        raise InputError(f"sun_visible: {len(req.sun_visible)} values for {N} local codes")
    if req.sun_weight is not None and len(req.sun_weight) != N:
        raise InputError(f"sun_weight: {len(req.sun_weight)} values for {N} local codes")
    if req.sun_weight is not None and req.sun_visible is not None:
        raise InputError("sun_weight and sun_visible: give one of them (sun_weight 0..1 or sun_visible true/false)")
    binary = wants_exr(accept)
    if binary and N > 1:
        raise HTTPException(406, f"Accept: {EXR_MEDIA_TYPE} returns one panorama; this request has {N} local codes")
    want = set(req.outputs)
    half = req.encoding == "exr-half"
    if not binary:
        check_response_size(N, want, half, settings.max_response_bytes, "local_codes")

    t_wait = time.perf_counter()
    with engine.slot():
        timing["queue"] = _ms(t_wait)
        t0 = time.perf_counter()
        z_sky = torch.tensor([req.sky_code], dtype=torch.float32)
        z_sun = torch.tensor([req.sun_code], dtype=torch.float32)
        drawn = sun is not None and sun.above_horizon
        sun_dir = torch.tensor([sun.direction], dtype=torch.float32) if drawn else None
        has = torch.tensor([drawn])
        irr = None if req.sun_irradiance is None else torch.tensor([req.sun_irradiance], dtype=torch.float32)
        dome = m.decode_dome(z_sky, z_sun, sun_dir, has, irr)
        timing["dome"] = _ms(t0)
        P_local = None
        if (binary and N == 1) or want & {"panoramas", "sh", "previews"}:
            t0 = time.perf_counter()
            on = (torch.tensor(req.sun_weight, dtype=torch.float32) if req.sun_weight is not None else
                  torch.tensor(req.sun_visible if req.sun_visible is not None else [True] * N, dtype=torch.bool))
            P_local = render_panoramas(m, torch.tensor(codes, dtype=torch.float32), z_sky, z_sun, sun_dir, drawn,
                                       on, dome)
            timing["render"] = _ms(t0)
        if binary:
            return exr_response(P_local[0] if N == 1 else dome.P_global[0], "local" if N == 1 else "sky_dome", half)
        sun_light = None
        if drawn and "sun_light" in want:
            E = m.sun_light(z_sun, sun_dir, has, dome=dome)
            sun_light = sun_light_out(sun_dir[0], E[0])
        t0 = time.perf_counter()
        out = RenderResponse(
            model=identity(m, q), sun=sun,
            sky_dome_exr=exr_b64(dome.P_global[0], half) if "sky_dome" in want else None,
            panoramas_exr=[exr_b64(P, half) for P in P_local] if P_local is not None and "panoramas" in want else None,
            sh=sh_outs(P_local) if P_local is not None and "sh" in want else None,
            sky_dome_png=b64(panorama_png(dome.P_global[0])) if "previews" in want else None,
            previews=previews_out(P_local) if P_local is not None and "previews" in want else None,
            sun_light=sun_light, timing_ms={})
        timing["encode"] = _ms(t0)
    timing["total"] = _ms(t_start)
    out.timing_ms = {k: round(v, 3) for k, v in timing.items()}
    return out


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3
