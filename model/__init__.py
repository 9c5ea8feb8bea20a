"""urbanlight's model package: the disentangled lighting estimator, its decoders, geometry, data and training.

Public surface (what the service and users import, from ``model`` itself): :class:`LightingModel` (the facade,
SPEC §6, the one model object: ``LightingModel.load(path, mode="balanced")``, ``m.with_mode("fast")``), the quality
modes it runs (:class:`QualityMode`, :data:`MODES`, :data:`DEFAULT_MODE`), the facade's result types, configs and
presets, errors; besides these the packages ``model.lighting``, ``model.exr``, ``model.imaging``, ``model.errors``,
``model.config`` and ``model.redact``.
"""

from __future__ import annotations

from model.errors import CheckpointError, InputError, ShapeError, UrbanLightError

__version__ = "0.1.0"

_LAZY = {
    "LightingModel": "model.facade", "ImageFeatures": "model.facade", "GlobalLighting": "model.facade",
    "LocalLighting": "model.facade", "DomeParts": "model.facade", "DEFAULT_WEIGHTS": "model.facade",
    "SUN_IRRADIANCE_MAX": "model.facade",
    "QualityMode": "model.modes", "MODES": "model.modes", "DEFAULT_MODE": "model.modes",
    "sh_addon_path": "model.addons", "choose_precision": "model.runtime",
    "get_config": "model.config", "PRESETS": "model.config",
}
"""Public names and the module that defines each; imported on first use (importing model.lighting, e.g. from the
data generator, must not build networks)."""

__all__ = [*_LAZY, "UrbanLightError", "InputError", "ShapeError", "CheckpointError", "__version__"]


def __getattr__(name: str):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module 'model' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(mod), name)
