"""GET /healthz (liveness, answers during load) and GET /v1/model (the model card)."""

from __future__ import annotations

from fastapi import APIRouter

from service.deps import EngineDep, ModelDep
from service.encoding import json_safe
from service.outputs import identity
from service.schemas import HealthResponse, InferenceStatus, Limits, ModelCardResponse

__all__ = ["router"]

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=HealthResponse)
async def healthz(engine: EngineDep) -> HealthResponse:
    """Liveness: runs on the event loop, never waits for an inference slot."""
    a = engine.admission
    return HealthResponse(status="ok", models=list(engine.models),
                          inference=InferenceStatus(running=a.running, waiting=a.waiting, capacity=a.capacity,
                                                    cached_images=len(engine.cache)))


@router.get("/v1/model", response_model=ModelCardResponse)
def model_card(engine: EngineDep, m: ModelDep) -> ModelCardResponse:
    """Identity, quality modes, parameter count, the model card (checkpoint meta and config) and the limits."""
    s = engine.settings
    return ModelCardResponse(
        model=identity(m, engine.default_quality), qualities=list(engine.models),
        parameters=sum(p.numel() for p in m.parameters()), card=json_safe(m.card),
        limits=Limits(max_body_bytes=s.max_body_bytes, max_image_pixels=s.max_image_pixels,
                      max_pixels_per_request=s.max_pixels_per_request, max_concurrency=s.max_concurrency,
                      queue_size=s.queue_size))
