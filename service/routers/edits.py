"""POST /v1/render: stateless lighting edits (decode codes under a sun position of your choice)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Request

from service import pipeline
from service.deps import EngineDep
from service.encoding import EXR_MEDIA_TYPE, wants_exr
from service.schemas import RenderRequest, RenderResponse

__all__ = ["router"]

router = APIRouter(prefix="/v1", tags=["edits"])


@router.post("/render", response_model=RenderResponse,
             responses={200: {"content": {EXR_MEDIA_TYPE: {}},
                              "description": "JSON, or with Accept: image/x-exr the single panorama as an EXR file "
                                             "(the one local code's panorama, or the sky dome without local codes)."},
                        406: {"description": "image/x-exr asked for more than one panorama"}})
def render(req: RenderRequest, engine: EngineDep, request: Request,
           accept: Annotated[str | None, Header()] = None):
    """Decode ``sky_code`` + ``sun_code`` (from any image) under a new sun, optionally with local codes.

    Moving the sun: same codes, new ``sun``. Swapping skies: another image's ``sky_code``. ``sun: null`` (or a sun
    below the horizon) renders without a sun. With ``datetime`` + ``latitude`` + ``longitude`` + ``heading_deg``,
    ``az = az_solar - heading`` wrapped to (-180, 180] (SPEC §2.3). Runs :func:`service.pipeline.render`.
    """
    return pipeline.render(engine, req, binary=wants_exr(accept),
                           timing={"queue": getattr(request.state, "queue_ms", 0.0)})
