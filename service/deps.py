"""Dependencies of the routers: the engine, the default model and the settings on ``app.state``.

They are ``async def`` on purpose: FastAPI runs a plain-``def`` dependency in the threadpool, so ``/healthz`` would
need a free worker thread; as coroutines they run on the event loop and ``/healthz`` answers however busy the
threadpool is with queued inference requests.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from model import LightingModel
from service.inference import Engine
from service.settings import Settings

__all__ = ["get_engine", "get_model", "get_app_settings", "EngineDep", "ModelDep", "SettingsDep"]


async def get_engine(request: Request) -> Engine:
    return request.app.state.engine


EngineDep = Annotated[Engine, Depends(get_engine)]


async def get_model(engine: EngineDep) -> LightingModel:
    """The model in the default quality mode (what every route holds: a :class:`model.LightingModel`)."""
    return engine.models[engine.default_quality]


ModelDep = Annotated[LightingModel, Depends(get_model)]


async def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


SettingsDep = Annotated[Settings, Depends(get_app_settings)]
