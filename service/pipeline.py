"""The estimate and render pipelines, as plain functions of an :class:`~service.inference.Engine`.

The HTTP routes (:mod:`service.routers.lighting`, :mod:`service.routers.edits`) parse their request into these
arguments and call them; the CLI (:mod:`service.cli`) calls them in-process with the same arguments. Both get the
same checks, the same work and the same answer schemas. Callers admit the request first (the service through
:mod:`service.gate`; the CLI runs one at a time).
"""

from __future__ import annotations

import math
import time

import torch
from fastapi import HTTPException
from fastapi.responses import Response

from model.errors import InputError
from model.lighting.frame import elaz_to_dir
from service.encoding import EXR_MEDIA_TYPE, b64, exr_response, finite, floats
from service.inference import Engine
from service.outputs import (check_response_size, exr_b64, identity, in_view, previews_out,
                             render_panoramas, sh_outs, sun_light_out, wrap_deg)
from service.previews import mask_png, panorama_png
from service.schemas import (EstimateResponse, FitInfo, GlobalOut, ImageInfo, PixelOut, RenderRequest,
                             RenderResponse, RenderSun, SunCandidate, SunOut, VisibilityOut)

__all__ = ["estimate", "render", "check_pixels_in_image", "resolve_sun", "solar_position"]


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def check_pixels_in_image(xy: torch.Tensor, width: int, height: int) -> None:
    """SPEC §2.4: -0.5 <= x <= W - 0.5, -0.5 <= y <= H - 0.5 (integers are pixel centres)."""
    for i, (x, y) in enumerate(xy.tolist()):
        if not (-0.5 <= x <= width - 0.5 and -0.5 <= y <= height - 0.5):
            raise InputError(f"pixels[{i}] = [{x:g}, {y:g}]: outside the {width}x{height} image; valid "
                             f"x in [-0.5, {width - 0.5:g}], y in [-0.5, {height - 0.5:g}] "
                             "(integers address pixel centres)")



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


def estimate(engine: Engine, data: bytes, xy_img: torch.Tensor, want: set[str], *, encoding: str = "exr",
             quality: str | None = None, fit: str = "resize", top_k: int | None = None, binary: bool = False,
             timing: dict[str, float] | None = None) -> EstimateResponse | Response:
    """Lighting of one photo (encoded bytes), globally and at the pixels ``xy_img`` ((N, 2) in its coordinates).

    ``want`` are output names with their implied sections (:func:`service.routers.lighting.parse_outputs`);
    ``binary`` answers the one panorama as an EXR response (HTTPException 406 for more than one pixel). Bad input
    is an InputError naming it; ``timing`` (ms) seeds the answer's ``timing_ms`` (the route's queue wait).
    """
    t_start = time.perf_counter()
    timing = dict(timing or {})
    settings = engine.settings
    N = xy_img.shape[0]
    if N > settings.max_pixels_per_request:
        raise InputError(f"pixels: {N} points exceed the limit of {settings.max_pixels_per_request} per request")
    if N and not bool(torch.isfinite(xy_img).all()):
        raise InputError("pixels: coordinates must be finite numbers")
    if binary and N > 1:
        raise HTTPException(406, f"Accept: {EXR_MEDIA_TYPE} returns one panorama; this request has {N} pixels "
                                 "(send one pixel, or none for the sky dome, or ask for JSON)")
    q, m = engine.model(quality)
    half = encoding == "exr-half"
    if not binary:
        check_response_size(N, want, half, settings.max_response_bytes, "pixels")
    k = top_k or settings.top_k

    with engine.inference():
        entry, hit, sha = engine.image(data, fit, q, timing)
        fitted = entry.fitted
        check_pixels_in_image(xy_img, fitted.width, fitted.height)
        xy_net = fitted.to_net(xy_img.to(torch.float32))
        with entry.lock:
            f = entry.features
            t0 = time.perf_counter()
            g = m.global_lighting(f)
            dome = m.decode_dome(g.z_sky, g.z_sun, g.sun_dir, g.has_sun, g.sun_irradiance)
            has_sun = bool(g.has_sun[0])
            E_sun = m.sun_light(dome, g.has_sun)
            timing["global"] = _ms(t0)

            loc = None
            need_pano = N > 0 and (binary or ("local" in want and bool(want & {"panoramas", "sh", "previews"})))
            if N > 0 and ("local" in want or binary):
                t0 = time.perf_counter()
                loc = m.local_lighting(f, xy_net[None])
                timing["local"] = _ms(t0)
            P_local = None
            if need_pano and loc is not None:
                t0 = time.perf_counter()
                P_local = m.local_panoramas(loc, g, dome)
                timing["render"] = _ms(t0)
            M_vis = m.visibility(f)[0, 0] if "visibility" in want else None

        if binary:
            return exr_response(P_local[0] if N == 1 else dome.P_global[0], "local" if N == 1 else "sky_dome", half)

        glob = None
        sun_light = None
        if "global" in want:
            sun = None
            if has_sun:
                sun = SunOut(azimuth_deg=finite(math.degrees(g.sun_az[0])),
                             elevation_deg=finite(math.degrees(g.sun_el[0])), direction=floats(g.sun_dir[0]),
                             top_k=[SunCandidate(azimuth_deg=finite(math.degrees(az)),
                                                 elevation_deg=finite(math.degrees(el)), probability=finite(p))
                                    for el, az, p in g.top_k(k)[0]])
                sun_light = sun_light_out(g.sun_dir[0], E_sun[0])
            irr = g.sun_irradiance
            glob = GlobalOut(sky_code=floats(g.z_sky[0]), sun_code=floats(g.z_sun[0]),
                             sun_irradiance=finite(irr[0]) if irr is not None and has_sun else None,
                             no_sun_probability=finite(g.no_sun_prob[0]), sun=sun,
                             sky_dome_exr=exr_b64(dome.P_global[0], half) if "sky_dome" in want else None,
                             sky_dome_png=b64(panorama_png(dome.P_global[0])) if "previews" in want else None)

        pixels_out = None
        if "local" in want:
            pixels_out = []
            if loc is not None:
                t0 = time.perf_counter()
                shs = sh_outs(P_local) if "sh" in want else None
                if shs is not None:
                    timing["sh"] = _ms(t0)
                t0 = time.perf_counter()
                prevs = previews_out(P_local) if "previews" in want else None
                if prevs is not None:
                    timing["previews"] = _ms(t0)
                t0 = time.perf_counter()
                vis = floats(loc.sun_visibility[0])
                seen = in_view(fitted, xy_img)
                codes = floats(loc.z_local[0])
                for i in range(N):
                    pixels_out.append(PixelOut(
                        x=float(xy_img[i, 0]), y=float(xy_img[i, 1]), x_net=finite(xy_net[i, 0]),
                        y_net=finite(xy_net[i, 1]), in_view=seen[i], sun_visibility=min(1.0, max(0.0, vis[i])),
                        visibility_class=loc.visibility_class[0][i], local_code=codes[i],
                        panorama_exr=exr_b64(P_local[i], half) if "panoramas" in want else None,
                        sh=shs[i] if shs else None, previews=prevs[i] if prevs else None))
                timing["encode_pixels"] = _ms(t0)

        visibility = None
        if M_vis is not None:
            visibility = VisibilityOut(width=M_vis.shape[1], height=M_vis.shape[0], png=b64(mask_png(M_vis)))

    timing["total"] = _ms(t_start)
    return EstimateResponse(
        model=identity(m, q),
        image=ImageInfo(width=fitted.width, height=fitted.height, sha256=sha, fit=FitInfo(**fitted.mapping()),
                        feature_cache="hit" if hit else "miss"),
        global_=glob, sun_light=sun_light, pixels=pixels_out, visibility=visibility,
        timing_ms={k_: round(v, 3) for k_, v in timing.items()})


def render(engine: Engine, req: RenderRequest, *, binary: bool = False,
           timing: dict[str, float] | None = None) -> RenderResponse | Response:
    """Decode ``sky_code`` + ``sun_code`` (from any image) under the request's sun, optionally with local codes.

    ``binary`` answers the one panorama as an EXR response (HTTPException 406 for more than one local code).
    """
    t_start = time.perf_counter()
    timing = dict(timing or {})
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
    if binary and N > 1:
        raise HTTPException(406, f"Accept: {EXR_MEDIA_TYPE} returns one panorama; this request has {N} local codes")
    want = set(req.outputs)
    half = req.encoding == "exr-half"
    if not binary:
        check_response_size(N, want, half, settings.max_response_bytes, "local_codes")

    with engine.inference():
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
            E = m.sun_light(dome, has)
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
