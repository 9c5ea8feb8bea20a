"""GET /healthz (liveness, answers during load) and GET /v1/model (the model card)."""

from __future__ import annotations

from fastapi import APIRouter, Request

from service.deps import EngineDep, ModelDep
from service.encoding import json_safe
from service.outputs import identity
from service.schemas import HealthResponse, InferenceStatus, Limits, ModelCardResponse, QualityModeInfo

__all__ = ["router"]

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=HealthResponse)
async def healthz(engine: EngineDep, request: Request) -> HealthResponse:
    """Liveness: runs on the event loop, never waits for an inference slot."""
    a = engine.admission
    waiting = a.waiting + request.app.state.gate.waiting  # queued on the event loop (service/gate.py) or in a thread
    return HealthResponse(status="ok", models=list(engine.models),
                          inference=InferenceStatus(running=a.running, waiting=waiting, capacity=a.capacity,
                                                    cached_images=len(engine.cache)))


@router.get("/v1/model", response_model=ModelCardResponse)
def model_card(engine: EngineDep, m: ModelDep) -> ModelCardResponse:
    """Identity, quality modes, parameter count, the model card (checkpoint meta and config) and the limits."""
    s = engine.settings
    return ModelCardResponse(
        model=identity(m, engine.default_quality), qualities=list(engine.models),
        modes=([QualityModeInfo(**engine.models.describe(q)) for q in engine.models]
               if hasattr(engine.models, "describe") else []),
        parameters=sum(p.numel() for p in m.parameters()), card=json_safe(m.card),
        limits=Limits(max_body_bytes=s.max_body_bytes, max_image_pixels=s.max_image_pixels,
                      max_pixels_per_request=s.max_pixels_per_request, max_concurrency=s.max_concurrency,
                      queue_size=s.queue_size))
