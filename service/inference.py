"""Inference plumbing: the loaded models by quality mode and the per-image feature cache.

Torch routes are plain ``def`` (FastAPI runs them in its threadpool, off the event loop). Admission (at most
``max_concurrency`` at once, ``queue_size`` more waiting) is :mod:`service.gate`'s, on the event loop, before a
route runs; in-process callers (the CLI) run one request at a time and need none.
"""

from __future__ import annotations

import dataclasses
import hashlib
import threading
import time
from collections import OrderedDict
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import torch

from model import MODES, ImageFeatures, LightingModel, QualityMode, choose_precision, sh_addon_path
from model.errors import CheckpointError, InputError
from model.imaging import FittedImage, decode_fitted
from service.encoding import excerpt
from service.settings import Settings

__all__ = ["CachedImage", "FeatureCache", "Engine", "Qualities", "load_models"]


@dataclass
class CachedImage:
    """A fitted image and its features; ``lock`` serialises facade calls that extend ``features`` lazily."""

    fitted: FittedImage
    features: ImageFeatures
    lock: threading.Lock = field(default_factory=threading.Lock)


class FeatureCache:
    """Bounded LRU of :class:`CachedImage` keyed by (image sha256, fit method, quality mode)."""

    def __init__(self, size: int):
        self.size = max(0, int(size))
        self._d: OrderedDict[tuple, CachedImage] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._d)

    def get(self, key: tuple) -> CachedImage | None:
        with self._lock:
            v = self._d.get(key)
            if v is not None:
                self._d.move_to_end(key)
            return v

    def put(self, key: tuple, value: CachedImage) -> None:
        if self.size == 0:
            return
        with self._lock:
            self._d[key] = value
            self._d.move_to_end(key)
            while len(self._d) > self.size:
                self._d.popitem(last=False)


def _public_source(spec: str) -> str:
    """How answers name an extra mode's checkpoint: ``preset:NAME`` as is, a file by its name only (never its
    folder: nothing the server says locates a file on its machine)."""
    return spec if spec.startswith("preset:") else Path(spec).name


class Qualities(Mapping):
    """The quality modes a service offers, by name: ``fast``, ``balanced``, ``best`` over ``settings.weights`` plus
    ``settings.extra_qualities``. A mode's model (:meth:`model.LightingModel.with_mode`) is made on first use; modes
    over the same weights are views of one :class:`~model.LightingModel` (one copy of the weights in memory). The default mode's model is
    loaded at once, so a bad checkpoint fails at start-up; an extra checkpoint's file must exist at start-up and is
    loaded on first use."""

    def __init__(self, settings: Settings):
        self.settings = settings
        base_mode = lambda mode: dataclasses.replace(mode, compile=mode.compile or settings.compile)  # noqa: E731
        self._specs: dict[str, tuple[QualityMode, str]] = {n: (base_mode(md), "default") for n, md in MODES.items()}
        for name, spec in settings.extra_qualities.items():
            mode = dataclasses.replace(MODES["best"], name=name,
                                       description=f"Custom model {_public_source(spec)} (best path).")
            self._specs[name] = (base_mode(mode), spec)
            if not spec.startswith("preset:") and not Path(spec).is_file():
                raise CheckpointError(f"extra quality {name!r}: {spec}: no such checkpoint file")
        if settings.default_quality not in self._specs:
            raise ValueError(f"default_quality {settings.default_quality!r} is not one of the modes "
                             f"{list(self._specs)}")
        self._models: dict[str, LightingModel] = {}
        self._runners: dict[str, LightingModel] = {}
        self._lock = threading.Lock()
        self.base(self._specs[settings.default_quality][1])

    def __iter__(self):
        return iter(self._specs)

    def __len__(self) -> int:
        return len(self._specs)

    def __contains__(self, name) -> bool:
        return name in self._specs

    def base(self, source: str) -> LightingModel:
        """The model of a source: "default" (settings.weights / the random preset), a path, or ``preset:NAME``."""
        with self._lock:
            m = self._models.get(source)
            if m is None:
                st = self.settings
                if source == "default":
                    m = (LightingModel.build(st.preset, seed=st.seed).to(st.device) if st.random_weights
                         else LightingModel.load(st.weights, device=st.device))
                elif source.startswith("preset:"):
                    m = LightingModel.build(source.split(":", 1)[1], seed=st.seed).to(st.device)
                else:
                    m = LightingModel.load(Path(source), device=st.device)
                self._models[source] = m
            return m

    def __getitem__(self, name: str) -> LightingModel:
        r = self._runners.get(name)
        if r is not None:
            return r
        mode, source = self._specs[name]
        m = self.base(source)
        with self._lock:
            r = self._runners.get(name)
            if r is None:
                st = self.settings
                default = source == "default" and not st.random_weights
                r = m.with_mode(mode, sh_path=st.sh_weights if default else None)
                self._runners[name] = r
            return r

    def loaded(self, name: str) -> bool:
        return name in self._runners

    def describe(self, name: str) -> dict:
        """What ``GET /v1/model`` says of a mode, without loading it."""
        mode, source = self._specs[name]
        r = self._runners.get(name)
        out = mode.to_dict()
        out.update(source="weights" if source == "default" else _public_source(source), loaded=r is not None,
                   default=name == self.settings.default_quality,
                   precision=r.precision if r is not None else choose_precision(mode.precision, self.settings.device,
                                                                                mode.name))
        if r is not None:
            i = r.identity
            out["local_decoder"] = i["local_decoder"]
            if i.get("note"):
                out["note"] = i["note"]
        elif mode.local_decoder == "sh":
            st = self.settings
            sh = st.sh_weights or (None if st.random_weights or source != "default" else sh_addon_path(st.weights))
            if sh is None or not Path(sh).is_file():
                out["note"] = "SH add-on not installed: the renderer decodes the panoramas"
        return out


def load_models(settings: Settings) -> Qualities:
    """The quality modes of ``settings`` (see :class:`Qualities`). Raises CheckpointError for a bad file."""
    return Qualities(settings)


class Engine:
    """What the pipeline uses: models by quality mode and the feature cache."""

    def __init__(self, settings: Settings, models: Qualities):
        if not models:
            raise ValueError("no models")
        self.settings = settings
        self.models = models
        self.default_quality = settings.default_quality if settings.default_quality in models else next(iter(models))
        self.cache = FeatureCache(settings.cache_size)

    def model(self, quality: str | None) -> tuple[str, LightingModel]:
        """(mode name, the model in that mode); ``None`` means the default mode."""
        q = quality or self.default_quality
        if q not in self.models:
            raise InputError(f"quality: unknown mode {excerpt(q)}; this server offers {list(self.models)}")
        return q, self.models[q]

    @contextmanager
    def inference(self) -> Iterator[None]:
        """Torch without autograd, for the model calls of one request (admitted by :mod:`service.gate`)."""
        with torch.inference_mode():
            yield

    def image(self, data: bytes, fit: str, quality: str, timing: dict[str, float]) -> tuple[CachedImage, bool, str]:
        """Decode + fit + encode an upload, or take its features from the cache.

        Runs in a worker thread of an admitted request: decoding is bounded by the output size
        (:func:`model.imaging.decode_fitted`: the header's pixel count and aspect ratio are checked first, then the
        image is decoded reduced), so no upload holds the event loop or more than one slot.

        Returns:
            (entry, cache_hit, sha256 of the bytes). Stage times in ms are added to ``timing``.
        """
        t0 = time.perf_counter()
        sha = hashlib.sha256(data).hexdigest()
        key = (sha, fit, quality)
        hit = self.cache.get(key)
        timing["hash"] = (time.perf_counter() - t0) * 1e3
        if hit is not None:
            return hit, True, sha
        _, m = self.model(quality)
        t0 = time.perf_counter()
        fitted = decode_fitted(data, fit, max_pixels=self.settings.max_image_pixels,
                               max_aspect=self.settings.max_aspect_ratio)
        timing["decode"] = (time.perf_counter() - t0) * 1e3  # decoding, EXIF orientation and the fit, together
        t0 = time.perf_counter()
        features = m.encode(fitted.image[None])
        timing["encode"] = (time.perf_counter() - t0) * 1e3
        entry = CachedImage(fitted=fitted, features=features)
        self.cache.put(key, entry)
        return entry, False, sha
