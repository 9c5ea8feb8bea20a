"""Service settings (pydantic-settings): environment variables prefixed ``URBANLIGHT_``.

Example: ``URBANLIGHT_WEIGHTS=/models/urbanlight-small.pt URBANLIGHT_MAX_CONCURRENCY=2 python -m service``.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

__all__ = ["Settings", "get_settings"]


class Settings(BaseSettings):
    """Everything the service reads from its environment (``URBANLIGHT_<FIELD>``)."""

    model_config = SettingsConfigDict(env_prefix="URBANLIGHT_", extra="ignore")

    weights: Path | None = None
    """Checkpoint of the default quality mode; None = the shipped default (``model/weights/``)."""
    random_weights: bool = False
    """Serve a model with random weights of ``preset`` instead of a checkpoint (tests, before weights ship)."""
    preset: str = "tiny"
    """Preset of the random-weights model."""
    seed: int = 0
    """Seed of the random-weights model."""
    default_quality: str = "balanced"
    """Mode of requests that name none: one of the built-in modes ``fast``, ``balanced``, ``best`` (model/modes.py;
    all three run ``weights``, sharing one copy of it) or of ``extra_qualities``."""
    extra_qualities: dict[str, str] = Field(default_factory=dict)
    """More quality modes: name -> checkpoint path, or ``preset:NAME`` for random weights (JSON in the env). They
    run the ``best`` execution path on their own model, loaded on first use; a built-in name is replaced."""
    sh_weights: Path | None = None
    """SH add-on of ``weights`` for the ``fast`` mode (model/addons.py); None = ``NAME-sh.pt`` beside ``weights``
    if it exists (else ``fast`` uses the renderer and says so in its identity)."""
    compile: bool = False
    """torch.compile the backbone, hourglass and renderer in every mode (opt-in: minutes of compiling on the first
    requests of each mode; falls back to eager if compiling fails)."""
    device: str = "cpu"
    """Torch device of the models."""
    torch_threads: int | None = None
    """``torch.set_num_threads`` at start-up; None keeps torch's default."""

    max_body_bytes: int = 25 * 1024 * 1024
    """Largest request body; beyond it a 413."""
    max_image_pixels: int = 40_000_000
    """Largest decoded image (width x height); beyond it a 422 (decompression-bomb guard)."""
    max_aspect_ratio: float = 32.0
    """Longest over shortest side of an upload; beyond it a 422, decided on the header before any pixel is decoded
    (a 40,000,000 x 1 strip never reaches the decoder). Panoramas of 360 degrees are 2:1 to 8:1."""
    max_pixels_per_request: int = 256
    """Most pixel positions in one /v1/estimate, or local codes in one /v1/render; beyond it a 422."""
    max_concurrency: int = 1
    """Inference calls running at once (each uses torch's intra-op threads)."""
    queue_size: int = 64
    """Requests waiting for an inference slot; one more gets a 503 with Retry-After. Waiters queue on the event loop
    (service/gate.py), each holding only its upload (at most ``max_body_bytes``), so memory stays bounded; 64 lets
    50 closed-loop clients queue without being shed."""
    queue_timeout_s: float = 60.0
    """A request that waited this long for a slot gets a 503 instead of waiting on (a full queue of shipped-model
    requests drains in about 10 s on 2 CPU cores)."""
    retry_after_s: int = 2
    """Value of the Retry-After header of a 503."""
    max_response_bytes: int = 8 * 1024 * 1024
    """Largest JSON answer, estimated before any work from the pixels (or local codes) and the outputs asked for
    (an upper bound per panorama, preview and SH block); beyond it a 422 that names the cap. 256 pixels with every
    output would be about 50 MB."""
    header_timeout_s: float = 10.0
    """A request line and headers must arrive within this many seconds of the connection opening (or of the
    previous answer); else a 408 and the connection is closed."""
    body_timeout_s: float = 30.0
    """A request body must arrive in full within this many seconds of its headers (25 MiB at 7 Mbit/s); else a 408
    and the connection is closed."""
    keep_alive_timeout_s: float = 5.0
    """An idle keep-alive connection is closed after this many seconds without a new request (uvicorn's
    ``timeout_keep_alive``)."""
    send_timeout_s: float = 30.0
    """A client that stops reading its answer is disconnected once the answer has waited this long to be sent."""
    max_header_bytes: int = 16384
    """Request line plus headers at most this large (h11's incomplete-event limit); beyond it a 400 and the
    connection is closed."""
    cache_size: int = 32
    """Per-image features kept (LRU keyed by image sha256, fit method and quality mode); 0 disables."""
    top_k: int = 3
    """Default number of sun candidates in ``global.sun.top_k``."""


def get_settings() -> Settings:
    """Settings from the environment."""
    return Settings()
