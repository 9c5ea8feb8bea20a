"""GET /healthz (liveness, answers during load) and GET /v1/model (the model card)."""

from __future__ import annotations

from fastapi import APIRouter, Request

from model.redact import redact_meta

from service.deps import EngineDep, ModelDep
from service.encoding import json_safe
from service.outputs import identity
from service.schemas import HealthResponse, InferenceStatus, Limits, ModelCardResponse, QualityModeInfo
from service.settings import Settings

__all__ = ["router", "limits_of"]

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=HealthResponse)
async def healthz(engine: EngineDep, request: Request) -> HealthResponse:
    """Liveness: runs on the event loop, never waits for an inference slot."""
    a = request.app.state.gate  # the admission controller, service/gate.py
    return HealthResponse(status="ok", models=list(engine.models),
                          inference=InferenceStatus(running=a.running, waiting=a.waiting, capacity=a.capacity,
                                                    cached_images=len(engine.cache)))


@router.get("/v1/model", response_model=ModelCardResponse)
def model_card(engine: EngineDep, m: ModelDep) -> ModelCardResponse:
    """Identity, quality modes, parameter count, the model card (checkpoint meta and config) and the limits.

    Everything in it names no folder, user or CPU of any machine: the checkpoint's meta is redacted by
    :mod:`model.redact` (absolute paths become relative names, machine keys are dropped), and so is the answer.
    """
    s = engine.settings
    card = dict(m.card)
    card["meta"] = redact_meta(card.get("meta") or {}, this_machine=True)
    out = ModelCardResponse(
        model=identity(m, engine.default_quality), qualities=list(engine.models),
        modes=[QualityModeInfo(**engine.models.describe(q)) for q in engine.models],
        parameters=sum(p.numel() for p in m.parameters()), card=json_safe(card),
        limits=limits_of(s))
    return ModelCardResponse.model_validate(redact_meta(out.model_dump(), this_machine=True, top=False))


def limits_of(s: Settings) -> Limits:
    """The limits of ``s`` as ``GET /v1/model`` reports them."""
    return Limits(**{k: getattr(s, k) for k in Limits.model_fields})
