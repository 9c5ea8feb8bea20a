"""Inference plumbing: the loaded models, bounded concurrency with a bounded queue, and the per-image feature cache.

Torch routes are plain ``def`` (FastAPI runs them in its threadpool, off the event loop). Each takes a slot with
:meth:`Engine.slot`: at most ``max_concurrency`` run at once, at most ``queue_size`` more wait; beyond that, or
after waiting ``queue_timeout_s``, :class:`Overloaded` is raised and answered as a 503 with ``Retry-After``.
"""

from __future__ import annotations

import hashlib
import threading
import time
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import torch

from model import LightingModel
from model.errors import InputError
from model.facade import ImageFeatures
from model.imaging import FittedImage, decode_image, fit_image
from service.settings import Settings

__all__ = ["Overloaded", "Admission", "CachedImage", "FeatureCache", "Engine", "load_models"]


class Overloaded(Exception):
    """All inference slots and queue places are taken (HTTP 503)."""

    def __init__(self, message: str, retry_after_s: int):
        super().__init__(message)
        self.retry_after_s = retry_after_s


class Admission:
    """At most ``max_concurrency`` holders at once, ``queue_size`` waiters; the rest are refused at once."""

    def __init__(self, max_concurrency: int, queue_size: int, timeout_s: float, retry_after_s: int):
        if max_concurrency < 1 or queue_size < 0:
            raise ValueError(f"max_concurrency must be >= 1 and queue_size >= 0, got {max_concurrency}, {queue_size}")
        self.max_concurrency = max_concurrency
        self.capacity = max_concurrency + queue_size
        self.timeout_s = timeout_s
        self.retry_after_s = retry_after_s
        self._sem = threading.Semaphore(max_concurrency)
        self._lock = threading.Lock()
        self._admitted = 0
        self._running = 0

    @property
    def running(self) -> int:
        return self._running

    @property
    def waiting(self) -> int:
        return self._admitted - self._running

    @contextmanager
    def slot(self) -> Iterator[None]:
        with self._lock:
            if self._admitted >= self.capacity:
                raise Overloaded(f"server busy: {self._running} requests running and {self.waiting} queued "
                                 f"(limit {self.capacity}); retry later", self.retry_after_s)
            self._admitted += 1
        try:
            if not self._sem.acquire(timeout=self.timeout_s):
                raise Overloaded(f"server busy: no inference slot within {self.timeout_s:g} s; retry later",
                                 self.retry_after_s)
            with self._lock:
                self._running += 1
            try:
                yield
            finally:
                with self._lock:
                    self._running -= 1
                self._sem.release()
        finally:
            with self._lock:
                self._admitted -= 1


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


def _load_one(spec: str | Path | None, settings: Settings, random_preset: str | None = None) -> LightingModel:
    if random_preset is not None:
        m = LightingModel.build(random_preset, seed=settings.seed)
        return m.to(settings.device)
    return LightingModel.load(spec, device=settings.device)


def load_models(settings: Settings) -> dict[str, LightingModel]:
    """The models of every quality mode (default mode first). Raises CheckpointError for a bad file."""
    models = {settings.default_quality: _load_one(settings.weights, settings,
                                                  settings.preset if settings.random_weights else None)}
    for name, spec in settings.extra_qualities.items():
        if spec.startswith("preset:"):
            models[name] = _load_one(None, settings, spec.split(":", 1)[1])
        else:
            models[name] = _load_one(Path(spec), settings)
    return models


class Engine:
    """What the routers use: models by quality mode, admission control and the feature cache."""

    def __init__(self, settings: Settings, models: dict[str, LightingModel]):
        if not models:
            raise ValueError("no models")
        self.settings = settings
        self.models = models
        self.default_quality = next(iter(models))
        self.admission = Admission(settings.max_concurrency, settings.queue_size, settings.queue_timeout_s,
                                   settings.retry_after_s)
        self.cache = FeatureCache(settings.cache_size)

    def model(self, quality: str | None) -> tuple[str, LightingModel]:
        q = quality or self.default_quality
        if q not in self.models:
            raise InputError(f"quality: unknown mode {q!r}; this server offers {sorted(self.models)}")
        return q, self.models[q]

    @contextmanager
    def slot(self) -> Iterator[None]:
        """An inference slot (raises Overloaded); inside it torch runs without autograd."""
        with self.admission.slot(), torch.inference_mode():
            yield

    def image(self, data: bytes, fit: str, quality: str, timing: dict[str, float]) -> tuple[CachedImage, bool, str]:
        """Decode + fit + encode an upload, or take its features from the cache.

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
        im = decode_image(data, max_pixels=self.settings.max_image_pixels)
        timing["decode"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        fitted = fit_image(im, method=fit)
        timing["fit"] = (time.perf_counter() - t0) * 1e3
        t0 = time.perf_counter()
        features = m.encode(fitted.image[None])
        timing["encode"] = (time.perf_counter() - t0) * 1e3
        entry = CachedImage(fitted=fitted, features=features)
        self.cache.put(key, entry)
        return entry, False, sha
