"""POST /v1/estimate: lighting of one uploaded photo, globally and at pixels."""

from __future__ import annotations

import json
import math
from typing import Annotated

import torch
from fastapi import APIRouter, Depends, File, Form, Header, Request, UploadFile

from model.errors import InputError
from service import pipeline
from service.deps import EngineDep
from service.encoding import EXR_MEDIA_TYPE, excerpt, wants_exr
from service.schemas import ESTIMATE_OUTPUTS, Encoding, EstimateResponse, FitMethod

__all__ = ["router", "parse_outputs", "parse_pixels"]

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


@router.post("/estimate", response_model=EstimateResponse,
             responses={200: {"content": {EXR_MEDIA_TYPE: {}},
                              "description": "JSON, or with Accept: image/x-exr the single panorama as an EXR file "
                                             "(the local panorama of the one pixel given, or the sky dome when no "
                                             "pixel is given)."},
                        406: {"description": "image/x-exr asked for more than one panorama"}})
def estimate(
    engine: EngineDep,
    request: Request,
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
    """Parses the form into :func:`service.pipeline.estimate`'s arguments and runs it. ``all_outputs`` (every
    ``outputs`` value of a repeated field, from :func:`form_outputs`) wins over ``outputs`` when given."""
    want = parse_outputs(all_outputs if all_outputs else outputs)
    xy_img = parse_pixels(pixels, engine.settings.max_pixels_per_request)
    return pipeline.estimate(engine, image.file.read(), xy_img, want, encoding=encoding, quality=quality, fit=fit,
                             top_k=top_k, binary=wants_exr(accept),
                             timing={"queue": getattr(request.state, "queue_ms", 0.0)})
