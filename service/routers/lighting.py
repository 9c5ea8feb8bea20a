"""POST /v1/estimate: lighting of one uploaded photo, globally and at pixels."""

from __future__ import annotations

import json
import math
import time
from typing import Annotated

import torch
from fastapi import APIRouter, Depends, File, Form, Header, HTTPException, Request, UploadFile

from model.errors import InputError
from service.deps import EngineDep
from service.encoding import exr_response, EXR_MEDIA_TYPE, b64, excerpt, finite, floats, wants_exr
from service.outputs import (check_response_size, exr_b64, identity, in_view, pixel_panoramas, previews_out, sh_outs,
                             sun_light_out)
from service.previews import mask_png, panorama_png
from service.schemas import (
    ESTIMATE_OUTPUTS,
    Encoding,
    EstimateResponse,
    FitInfo,
    FitMethod,
    GlobalOut,
    ImageInfo,
    PixelOut,
    SunCandidate,
    SunOut,
    VisibilityOut,
)

__all__ = ["router", "parse_outputs", "parse_pixels", "check_pixels_in_image"]

router = APIRouter(prefix="/v1", tags=["lighting"])

DEFAULT_OUTPUTS = "global,local"
_IMPLIES = {"sky_dome": "global", "sh": "local", "panoramas": "local"}


def parse_outputs(text: str | list[str] | None) -> set[str]:
    """Output names -> set, with implied sections added: a comma-separated string, a JSON list, or several such
    values (a repeated form field). Nothing given means the default; values that name nothing (",,,") are an
    InputError, as are unknown names.

    Example:
        >>> sorted(parse_outputs("sky_dome, sh"))
        ['global', 'local', 'sh', 'sky_dome']
        >>> sorted(parse_outputs(["global", "visibility"]))
        ['global', 'visibility']
    """
    texts = [t for t in ([text] if isinstance(text, str) or text is None else text) if (t or "").strip()]
    if not texts:
        texts = [DEFAULT_OUTPUTS]
    items: list[str] = []
    for t in texts:
        t = t.strip()
        if t.startswith("["):
            got = _load_json(t, "outputs", "a list of names")
            if not isinstance(got, list) or not all(isinstance(i, str) for i in got):
                raise InputError("outputs: expected a list of names")
            items += [i.strip() for i in got if i.strip()]
        else:
            items += [i.strip() for i in t.split(",") if i.strip()]
    if not items:
        raise InputError(f"outputs: names no output; choose one or more of {list(ESTIMATE_OUTPUTS)}")
    bad = [i for i in items if i not in ESTIMATE_OUTPUTS]
    if bad:
        raise InputError(f"outputs: unknown {', '.join(excerpt(b, 30) for b in bad[:3])}"
                         f"{f' and {len(bad) - 3} more' if len(bad) > 3 else ''}; choose from {list(ESTIMATE_OUTPUTS)}")
    out = set(items)
    out |= {_IMPLIES[i] for i in items if i in _IMPLIES}
    return out


SINGLE_FIELDS = ("image", "pixels", "encoding", "quality", "fit", "top_k")
"""Form fields of /v1/estimate given at most once (``outputs`` may repeat: its values are joined)."""


async def form_outputs(request: Request) -> list[str]:
    """Dependency of /v1/estimate: refuses a single-valued field given twice (two ``image`` parts would otherwise
    leave one silently unused) and returns every ``outputs`` value. The form is FastAPI's, parsed once."""
    form = await request.form()
    for name in SINGLE_FIELDS:
        n = len(form.getlist(name))
        if n > 1:
            raise InputError(f"{name}: given {n} times; send it once")
    return [v for v in form.getlist("outputs") if isinstance(v, str)]


def _load_json(text: str, field: str, expected: str):
    """``json.loads`` of a form field; every way it can fail is an InputError naming the field.

    Besides syntax errors that covers integers of more than 4300 digits (ValueError) and nesting deeper than the
    interpreter's recursion limit (RecursionError).
    """
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{field}: not valid JSON ({e.msg} at position {e.pos}); expected {expected}") from None
    except (ValueError, RecursionError) as e:
        raise InputError(f"{field}: unusable JSON ({str(e)[:80]}); expected {expected}") from None


def _number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _finite_number(v: int | float) -> bool:
    """Finite and representable as a float (an integer of 400 digits is not: float() overflows)."""
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def parse_pixels(text: str, limit: int) -> torch.Tensor:
    """JSON ``[[x, y], ...]`` -> (N, 2) float64 tensor; checks the structure, finiteness and the count."""
    text = (text or "").strip() or "[]"
    pts = _load_json(text, "pixels", "[[x, y], ...]")
    if not isinstance(pts, list):
        raise InputError("pixels: expected a JSON list of [x, y] pairs")
    if len(pts) > limit:
        raise InputError(f"pixels: {len(pts)} points exceed the limit of {limit} per request")
    for i, p in enumerate(pts):
        if not (isinstance(p, list) and len(p) == 2 and all(_number(v) for v in p)):
            raise InputError(f"pixels[{i}] = {json.dumps(p)[:60]}: expected a pair of numbers [x, y]")
        if not all(_finite_number(v) for v in p):
            raise InputError(f"pixels[{i}] = {json.dumps(p)[:60]}: coordinates must be finite numbers")
    return torch.tensor(pts, dtype=torch.float64).reshape(-1, 2)


def check_pixels_in_image(xy: torch.Tensor, width: int, height: int) -> None:
    """SPEC §2.4: -0.5 <= x <= W - 0.5, -0.5 <= y <= H - 0.5 (integers are pixel centres)."""
    for i, (x, y) in enumerate(xy.tolist()):
        if not (-0.5 <= x <= width - 0.5 and -0.5 <= y <= height - 0.5):
            raise InputError(f"pixels[{i}] = [{x:g}, {y:g}]: outside the {width}x{height} image; valid "
                             f"x in [-0.5, {width - 0.5:g}], y in [-0.5, {height - 0.5:g}] "
                             "(integers address pixel centres)")


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


@router.post("/estimate", response_model=EstimateResponse,
             responses={200: {"content": {EXR_MEDIA_TYPE: {}},
                              "description": "JSON, or with Accept: image/x-exr the single panorama as an EXR file "
                                             "(the local panorama of the one pixel given, or the sky dome when no "
                                             "pixel is given)."},
                        406: {"description": "image/x-exr asked for more than one panorama"}})
def estimate(
    engine: EngineDep,
    image: Annotated[UploadFile, File(description="JPEG, PNG or WebP (also GIF, BMP, TIFF), any aspect; at most "
                                                  "max_image_pixels pixels (else 422) in a body of at most "
                                                  "max_body_bytes (else 413): see the limits above and "
                                                  "GET /v1/model.")],
    pixels: Annotated[str, Form(description="JSON [[x, y], ...] in the uploaded image's pixel coordinates "
                                            "(integers = pixel centres); may be empty; at most "
                                            "max_pixels_per_request points (else 422).")] = "[]",
    outputs: Annotated[str, Form(description="Comma-separated or a JSON list, or the field repeated: global, "
                                             "local, visibility, sh, previews, sky_dome, panoramas (sky_dome "
                                             "implies global; sh and panoramas imply local); one that names "
                                             "nothing is a 422. Pixels x outputs are capped by "
                                             "max_response_bytes (else 422).")]
    = DEFAULT_OUTPUTS,
    encoding: Annotated[Encoding, Form(description="Panoramas in JSON: 'exr' (float32) or 'exr-half' "
                                                   "(float16, clamped to 65504).")] = "exr",
    quality: Annotated[str | None, Form(description="Quality mode (GET /v1/model lists them).")] = None,
    fit: Annotated[FitMethod, Form(description="resize (default: stretch to 320x240, every pixel stays), crop "
                                               "(centre 4:3 crop) or pad (grey letterbox).")] = "resize",
    top_k: Annotated[int | None, Form(ge=1, le=16, description="Sun candidates to list.")] = None,
    accept: Annotated[str | None, Header()] = None,
    all_outputs: Annotated[list[str] | None, Depends(form_outputs)] = None,
):
    """``all_outputs`` (every ``outputs`` value of a repeated field, from :func:`form_outputs`) wins over
    ``outputs`` when given; in-process callers (the CLI) pass ``outputs`` only."""
    t_start = time.perf_counter()
    timing: dict[str, float] = {}
    settings = engine.settings
    want = parse_outputs(all_outputs if all_outputs else outputs)
    xy_img = parse_pixels(pixels, settings.max_pixels_per_request)
    N = xy_img.shape[0]
    binary = wants_exr(accept)
    if binary and N > 1:
        raise HTTPException(406, f"Accept: {EXR_MEDIA_TYPE} returns one panorama; this request has {N} pixels "
                                 "(send one pixel, or none for the sky dome, or ask for JSON)")
    q, m = engine.model(quality)
    half = encoding == "exr-half"
    if not binary:
        check_response_size(N, want, half, settings.max_response_bytes, "pixels")
    k = top_k or settings.top_k
    data = image.file.read()

    t_wait = time.perf_counter()
    with engine.slot():
        timing["queue"] = _ms(t_wait)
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
            E_sun = m.sun_light(g.z_sun, g.sun_dir, g.has_sun, dome=dome)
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
                P_local = pixel_panoramas(m, loc, g, has_sun, dome)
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
