"""urbanlight's HTTP service: a thin FastAPI app over ``model.LightingModel`` (``create_app(settings)``)."""

from __future__ import annotations

__all__ = ["create_app", "Settings"]


def __getattr__(name: str):
    # Lazy, so that `import service.settings` does not import torch and the model.
    if name == "create_app":
        from service.main import create_app

        return create_app
    if name == "Settings":
        from service.settings import Settings

        return Settings
    raise AttributeError(f"module 'service' has no attribute {name!r}")
