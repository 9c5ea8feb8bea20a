"""urbanlight's model package: the disentangled lighting estimator, its decoders, geometry, data and training.

Public surface: :class:`LightingModel` (the facade, SPEC §6), configs and presets, errors.
"""

from __future__ import annotations

from model.errors import CheckpointError, InputError, ShapeError, UrbanLightError

__version__ = "0.1.0"

__all__ = ["LightingModel", "get_config", "PRESETS", "UrbanLightError", "InputError", "ShapeError",
           "CheckpointError", "__version__"]


def __getattr__(name: str):
    # Lazy: importing model.lighting (e.g. from the data generator) must not build networks.
    if name == "LightingModel":
        from model.facade import LightingModel

        return LightingModel
    if name in ("get_config", "PRESETS"):
        from model import config

        return getattr(config, name)
    raise AttributeError(f"module 'model' has no attribute {name!r}")
