"""Python client of the urbanlight HTTP API, sync (:class:`Client`) and async (:class:`AsyncClient`), over httpx.

    from service.client import Client
    with Client("http://127.0.0.1:8000") as c:
        est = c.estimate("street.jpg", pixels=[(400, 610), (1210, 540)])
        print(est.sun, est.pixels[0].visibility_class, est.panoramas[0].shape)   # (64, 128, 3) float32
        edit = c.render(est, sun=(60, 25))                                      # same codes, the sun moved

Results are the service's own pydantic models (``service.schemas``): :class:`EstimateResult` *is* an
``EstimateResponse`` and :class:`RenderResult` a ``RenderResponse``, with the panoramas decoded to numpy arrays
(``(H, W, 3)`` float32, linear HDR relative to the photo's exposure, row 0 at the zenith; frame of SPEC §2:
z up, y = camera forward, x = right). The client needs neither torch nor the model.

Errors: an HTTP error answer raises :class:`APIError` (``status``, ``kind``, ``detail`` from the service's
``{"error", "detail"}`` body). Connection errors (refused, reset, dropped before an answer) are retried
``retries`` times with exponential back-off, then raise :class:`ConnectionFailed`; a 503 ``overloaded`` is retried
after its ``Retry-After``. A request that gets no answer within ``timeout`` raises :class:`RequestTimeout` and is
not retried (the server may still be working on it). Both endpoints are pure functions of their inputs, so a
retried request is safe.
"""

from __future__ import annotations

import asyncio
import base64
import datetime as dt
import io
import json
import math
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, BinaryIO, Self

import httpx
import numpy as np
from pydantic import ConfigDict, Field

from model.exr import exr_from_bytes
from service.schemas import (
    ESTIMATE_OUTPUTS,
    EstimateResponse,
    HealthResponse,
    ModelCardResponse,
    RenderRequest,
    RenderResponse,
    SunOut,
)

__all__ = ["Client", "AsyncClient", "EstimateResult", "RenderResult", "ClientError", "APIError",
           "ConnectionFailed", "RequestTimeout", "DEFAULT_OUTPUTS", "RENDER_OUTPUTS", "render_request",
           "codes_from", "decode_exr", "decode_png"]

DEFAULT_OUTPUTS: tuple[str, ...] = ("global", "local", "sky_dome", "panoramas")
"""Outputs the client asks /v1/estimate for by default (``"all"`` asks for every output)."""
RENDER_OUTPUTS: tuple[str, ...] = ("sky_dome", "panoramas", "sun_light")
"""Outputs the client asks /v1/render for by default (the service's default)."""
DEFAULT_URL = "http://127.0.0.1:8000"

Photo = bytes | bytearray | memoryview | str | os.PathLike | BinaryIO | tuple | Any
"""JPEG/PNG/WebP bytes (or a (file name, bytes) pair), a path, a binary file object, a PIL image or an (H, W, 3)
array (uint8, or float in [0, 1])."""

# Connection errors where the request never got an answer: safe to retry.
_RETRYABLE = (httpx.NetworkError, httpx.ConnectTimeout, httpx.RemoteProtocolError)


# ---------------------------------------------------------------------------------------------------- errors
class ClientError(Exception):
    """Base of the client's errors."""


class APIError(ClientError):
    """The service answered with an error status (4xx/5xx). ``kind`` and ``detail`` are the service's own words."""

    def __init__(self, status: int, kind: str, detail: Any, errors: list | None = None,
                 retry_after: float | None = None, method: str = "", url: str = ""):
        self.status, self.kind, self.detail, self.errors = status, kind, detail, errors
        self.retry_after, self.method, self.url = retry_after, method, url
        text = detail if isinstance(detail, str) else json.dumps(detail)
        super().__init__(f"HTTP {status} {kind}: {text}" + (f" ({method} {url})" if url else ""))

    @classmethod
    def from_response(cls, r: httpx.Response) -> APIError:
        try:
            body = r.json()
        except ValueError:
            body = None
        if not isinstance(body, dict):
            body = {"error": "http_error", "detail": (r.text or r.reason_phrase or "")[:500]}
        return cls(r.status_code, str(body.get("error", "error")), body.get("detail", ""), body.get("errors"),
                   _retry_after(r), r.request.method, str(r.request.url))


class ConnectionFailed(ClientError):
    """No connection to the service (refused, reset, dropped) after every retry."""

    def __init__(self, message: str, attempts: int):
        self.attempts = attempts
        super().__init__(message)


class RequestTimeout(ClientError):
    """The service did not answer within the timeout (not retried: it may still be working)."""


def _retry_after(r: httpx.Response) -> float | None:
    v = r.headers.get("retry-after")
    try:
        return max(0.0, float(v)) if v is not None else None
    except ValueError:
        return None


# ---------------------------------------------------------------------------------------------------- results
def decode_exr(b64_or_bytes: str | bytes) -> np.ndarray:
    """An EXR (base64 text or file bytes) as an (H, W, 3) float32 array."""
    data = base64.b64decode(b64_or_bytes, validate=True) if isinstance(b64_or_bytes, str) else b64_or_bytes
    return exr_from_bytes(data)


def decode_png(b64_or_bytes: str | bytes) -> np.ndarray:
    """A PNG (base64 text or bytes) as a uint8 array ((H, W), (H, W, 3) or (H, W, 4))."""
    from PIL import Image

    data = base64.b64decode(b64_or_bytes, validate=True) if isinstance(b64_or_bytes, str) else b64_or_bytes
    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im).copy()


class EstimateResult(EstimateResponse):
    """``EstimateResponse`` plus the panoramas as numpy arrays (excluded from ``model_dump``).

    ``sky_dome``: (32, 128, 3) or None (output ``sky_dome`` not asked for); ``panoramas``: one (64, 128, 3) per
    pixel, in the order of ``pixels`` (None without output ``panoramas``); ``visibility_map``: M_vis (240, 320)
    float32 in [0, 1] on the network grid (output ``visibility``).
    """

    model_config = ConfigDict(populate_by_name=True, arbitrary_types_allowed=True)

    sky_dome: np.ndarray | None = Field(None, exclude=True, repr=False)
    panoramas: list[np.ndarray] | None = Field(None, exclude=True, repr=False)
    visibility_map: np.ndarray | None = Field(None, exclude=True, repr=False)

    @property
    def sun(self) -> SunOut | None:
        """The estimated sun (None: no sun, or no output ``global``)."""
        return self.global_.sun if self.global_ is not None else None

    @classmethod
    def from_json(cls, data: Mapping) -> EstimateResult:
        res = cls.model_validate(data)
        g = res.global_
        if g is not None and g.sky_dome_exr:
            res.sky_dome = decode_exr(g.sky_dome_exr)
        if res.pixels is not None and all(p.panorama_exr for p in res.pixels):
            res.panoramas = [decode_exr(p.panorama_exr) for p in res.pixels]  # [] for no pixels
        if res.visibility is not None:
            res.visibility_map = decode_png(res.visibility.png).astype(np.float32) / 255.0
        return res


class RenderResult(RenderResponse):
    """``RenderResponse`` plus ``sky_dome`` (32, 128, 3) and ``panoramas`` [(64, 128, 3), ...] as numpy arrays."""

    model_config = ConfigDict(arbitrary_types_allowed=True)

    sky_dome: np.ndarray | None = Field(None, exclude=True, repr=False)
    panoramas: list[np.ndarray] | None = Field(None, exclude=True, repr=False)

    @classmethod
    def from_json(cls, data: Mapping) -> RenderResult:
        res = cls.model_validate(data)
        if res.sky_dome_exr:
            res.sky_dome = decode_exr(res.sky_dome_exr)
        if res.panoramas_exr is not None:
            res.panoramas = [decode_exr(e) for e in res.panoramas_exr]
        return res


# ---------------------------------------------------------------------------------------------------- requests
def _sniff(data: bytes) -> str:
    if data[:3] == b"\xff\xd8\xff":
        return "image/jpeg"
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return "image/png"
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "image/webp"
    return "application/octet-stream"


def _photo(photo: Photo) -> tuple[str, bytes, str]:
    """(file name, bytes, media type) of any accepted photo value."""
    name = "photo"
    if isinstance(photo, tuple) and len(photo) == 2 and isinstance(photo[1], (bytes, bytearray, memoryview)):
        name, photo = str(photo[0]) or "photo", photo[1]
    if isinstance(photo, (bytes, bytearray, memoryview)):
        data = bytes(photo)
    elif isinstance(photo, (str, os.PathLike)):
        p = Path(photo)
        data, name = p.read_bytes(), p.name
    elif hasattr(photo, "read"):
        data = photo.read()
        name = Path(getattr(photo, "name", "photo") or "photo").name
        if isinstance(data, str):
            raise TypeError("photo: open the file in binary mode ('rb')")
    else:
        from PIL import Image

        if isinstance(photo, np.ndarray):
            a = photo
            if a.dtype != np.uint8:
                a = (np.clip(np.nan_to_num(a.astype(np.float64)), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
            photo = Image.fromarray(a)
        if not isinstance(photo, Image.Image):
            raise TypeError(f"photo: expected bytes, a path, a binary file, a PIL image or an array, "
                            f"not {type(photo).__name__}")
        buf = io.BytesIO()
        photo.convert("RGB").save(buf, format="PNG")
        data, name = buf.getvalue(), "photo.png"
    return name, data, _sniff(data)


def _outputs(outputs: str | Iterable[str]) -> str:
    if isinstance(outputs, str):
        return ",".join(ESTIMATE_OUTPUTS) if outputs.strip() == "all" else outputs
    return ",".join(outputs)


def _pixels(pixels) -> str:
    if pixels is None:
        return "[]"
    pts = np.asarray(pixels, dtype=np.float64).reshape(-1, 2) if len(pixels) else np.zeros((0, 2))
    return json.dumps([[_num(x), _num(y)] for x, y in pts.tolist()])


def _num(v: float):
    return int(v) if math.isfinite(v) and float(v).is_integer() and abs(v) < 2**53 else v


def _estimate_form(pixels, outputs, quality, fit, top_k, encoding) -> dict[str, str]:
    form = {"pixels": _pixels(pixels), "outputs": _outputs(outputs), "fit": fit, "encoding": encoding}
    if quality is not None:
        form["quality"] = quality
    if top_k is not None:
        form["top_k"] = str(int(top_k))
    return form


def codes_from(obj: Any) -> dict[str, Any]:
    """The lighting codes of an estimate, for :func:`render_request`.

    Accepts an ``EstimateResponse`` (or :class:`EstimateResult`), its JSON (the API's answer, the CLI's
    ``sun.json``, the demo page's ``estimate.json``), or a plain mapping with ``sky_code``, ``sun_code`` and
    optionally ``sun_irradiance``, ``local_codes``, ``sun_visible``, ``sun_weight``, ``sun``.

    Returns:
        {sky_code, sun_code, sun_irradiance (or None), local_codes, sun_visible, sun_weight, sun (az, el) or None, pixels [(x, y), ...] or
        None}.
    """
    if isinstance(obj, EstimateResponse):
        obj = obj.model_dump(mode="json", by_alias=True)
    if not isinstance(obj, Mapping):
        raise TypeError(f"codes: expected an estimate or a mapping, not {type(obj).__name__}")
    g = obj.get("global")
    if isinstance(g, Mapping):
        if "sky_code" not in g or "sun_code" not in g:
            raise ValueError("codes: 'global' has no sky_code / sun_code")
        px = obj.get("pixels") or []
        sun = g.get("sun")
        return {"sky_code": list(g["sky_code"]), "sun_code": list(g["sun_code"]),
                "sun_irradiance": g.get("sun_irradiance"),
                "local_codes": [list(p["local_code"]) for p in px] or None,
                "sun_visible": [p.get("visibility_class") != "shadowed" for p in px] or None,
                "sun_weight": [sun_weight_of(p) for p in px] or None,
                "sun": (float(sun["azimuth_deg"]), float(sun["elevation_deg"])) if sun else None,
                "pixels": [(p["x"], p["y"]) for p in px] or None}
    if "sky_code" in obj and "sun_code" in obj:
        sun = obj.get("sun")
        if isinstance(sun, Mapping):
            sun = (float(sun["azimuth_deg"]), float(sun["elevation_deg"]))
        return {"sky_code": list(obj["sky_code"]), "sun_code": list(obj["sun_code"]),
                "sun_irradiance": obj.get("sun_irradiance"),
                "local_codes": [list(c) for c in obj["local_codes"]] if obj.get("local_codes") else None,
                "sun_visible": list(obj["sun_visible"]) if obj.get("sun_visible") is not None else None,
                "sun_weight": list(obj["sun_weight"]) if obj.get("sun_weight") is not None else None,
                "sun": tuple(sun) if sun is not None else None, "pixels": obj.get("pixels")}
    raise ValueError("codes: no lighting codes found (expected an estimate with 'global' and 'pixels', or "
                     "'sky_code' and 'sun_code')")


_UNSET: Any = object()


def sun_weight_of(pixel: Mapping) -> float:
    """The sun weight ``w`` of an estimate's point, the fraction of the sun its panorama carries (SPEC §2.3):
    1 for "lit", 0 for "shadowed", its ``sun_visibility`` (the probability that it is lit) for "uncertain"."""
    c = pixel.get("visibility_class")
    if c == "lit":
        return 1.0
    if c == "shadowed":
        return 0.0
    return min(1.0, max(0.0, float(pixel.get("sun_visibility") or 0.0)))


def _sun_value(sun) -> dict | None:
    if sun is None:
        return None
    if isinstance(sun, Mapping):
        return {"azimuth_deg": sun["azimuth_deg"], "elevation_deg": sun["elevation_deg"]}
    if hasattr(sun, "azimuth_deg"):
        return {"azimuth_deg": sun.azimuth_deg, "elevation_deg": sun.elevation_deg}
    az, el = sun
    return {"azimuth_deg": float(az), "elevation_deg": float(el)}


def render_request(codes: Any = None, *, sun: Any = _UNSET, datetime: dt.datetime | str | None = None,
                   latitude: float | None = None, longitude: float | None = None, heading_deg: float | None = None,
                   sky_code: Sequence[float] | None = None, sun_code: Sequence[float] | None = None,
                   local_codes: Sequence[Sequence[float]] | None = None, sun_visible: Sequence[bool] | None = None,
                   sun_weight: Sequence[float] | None = None, sun_irradiance: Any = _UNSET,
                   outputs: Iterable[str] = RENDER_OUTPUTS,
                   encoding: str = "exr",
                   quality: str | None = None) -> RenderRequest:
    """A validated ``RenderRequest`` (the service's model), from an estimate and/or explicit codes.

    Args:
        codes: an estimate (see :func:`codes_from`), a ``RenderRequest`` (returned as is when nothing else is
            given), or None (then ``sky_code`` and ``sun_code`` are required).
        sun: ``(azimuth_deg, elevation_deg)``, a mapping / ``SunPosition``, or None for no sun. Default: the
            estimate's own sun, unless ``datetime`` is given.
        datetime, latitude, longitude, heading_deg: the sun from a timezone-aware time and place instead
            (``heading_deg``: compass bearing of camera-forward, 0 = north, 90 = east).
        sky_code, sun_code, local_codes, sun_visible: override the estimate's. ``sun_weight`` (0..1 per local
            code, the fraction of the direct sun kept) replaces ``sun_visible``.
        sun_irradiance: the sun's irradiance to decode it with (it keeps that brightness wherever it is put).
            Default: the estimate's (``global.sun_irradiance``; null for weights without the irradiance head);
            None: as ``sun_code`` decodes at the new position.

    Raises:
        pydantic.ValidationError: codes of the wrong length, non-finite values, ... (checked before sending).
    """
    if isinstance(codes, RenderRequest):
        return codes
    base = codes_from(codes) if codes is not None else {}
    body: dict[str, Any] = {
        "sky_code": list(sky_code) if sky_code is not None else base.get("sky_code"),
        "sun_code": list(sun_code) if sun_code is not None else base.get("sun_code"),
        "outputs": list(outputs), "encoding": encoding,
    }
    irr = base.get("sun_irradiance") if sun_irradiance is _UNSET else sun_irradiance
    if irr is not None:
        body["sun_irradiance"] = irr
    lc = local_codes if local_codes is not None else base.get("local_codes")
    if lc is not None:
        body["local_codes"] = np.asarray(lc, dtype=np.float64).reshape(len(lc), -1).tolist() if len(lc) else []
    # the estimate's own pixels keep their sun weights (sun_weight_of: the verdict's w, SPEC 2.3) unless the call
    # gives codes, verdicts or weights of its own
    own = lc is not None and local_codes is None and sun_visible is None and sun_weight is None
    sw = sun_weight if sun_weight is not None else (base.get("sun_weight") if own else None)
    sv = sun_visible if sun_visible is not None else (base.get("sun_visible") if own and sw is None else None)
    if sw is not None:
        body["sun_weight"] = [float(v) for v in sw]
    if sv is not None:
        body["sun_visible"] = [bool(v) for v in sv]
    if datetime is not None:
        body.update(datetime=datetime, latitude=latitude, longitude=longitude, heading_deg=heading_deg)
        if sun is not _UNSET:
            body["sun"] = _sun_value(sun)
    else:
        body["sun"] = _sun_value(base.get("sun") if sun is _UNSET else sun)
    if quality is not None:
        body["quality"] = quality
    return RenderRequest.model_validate(body)


def _render_json(req: RenderRequest) -> dict:
    return req.model_dump(mode="json", exclude_unset=True)


# ---------------------------------------------------------------------------------------------------- clients
class _Base:
    def __init__(self, url: str, timeout: float | None, retries: int, backoff_s: float, retry_overloaded: bool,
                 max_retry_wait_s: float):
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        self.url = url.rstrip("/")
        self.timeout = timeout
        self.retries = retries
        self.backoff_s = backoff_s
        self.retry_overloaded = retry_overloaded
        self.max_retry_wait_s = max_retry_wait_s

    def _timeout(self) -> httpx.Timeout:
        if self.timeout is None:
            return httpx.Timeout(None, connect=10.0)
        return httpx.Timeout(self.timeout, connect=min(10.0, self.timeout))

    def _wait(self, attempt: int, r: httpx.Response | None = None) -> float:
        if r is not None:
            ra = _retry_after(r)
            if ra is not None:
                return min(ra, self.max_retry_wait_s)
        return min(self.backoff_s * (2 ** attempt), self.max_retry_wait_s)

    def _outcome(self, method: str, path: str, attempt: int, result) -> tuple[str, Any]:
        """('retry', seconds) | ('raise', exc) | ('ok', response) for one attempt's result."""
        full = f"{self.url}{path}"
        if isinstance(result, httpx.TimeoutException) and not isinstance(result, httpx.ConnectTimeout):
            return "raise", RequestTimeout(f"{method} {full}: no answer within {self.timeout} s (the server may be "
                                           "busy; raise the timeout)")
        if isinstance(result, _RETRYABLE):
            if attempt < self.retries:
                return "retry", self._wait(attempt)
            return "raise", ConnectionFailed(f"cannot reach the urbanlight service at {self.url} ({method} {path}) "
                                             f"after {attempt + 1} attempt{'s' if attempt else ''}: "
                                             f"{type(result).__name__}: {result}", attempt + 1)
        if isinstance(result, httpx.HTTPError):
            return "raise", ConnectionFailed(f"{method} {full}: {type(result).__name__}: {result}", attempt + 1)
        r: httpx.Response = result
        if r.status_code == 503 and self.retry_overloaded and attempt < self.retries:
            return "retry", self._wait(attempt, r)
        if r.status_code >= 400:
            return "raise", APIError.from_response(r)
        return "ok", r


class Client(_Base):
    """Synchronous client. Use as a context manager, or call :meth:`close`.

    Args:
        url: the service's base URL.  timeout: seconds to wait for an answer (None: no limit; connecting always
            gives up after 10 s).  retries: extra attempts after a connection error or a 503.
        backoff_s: first wait between attempts (doubles each time).  retry_overloaded: retry 503 ``overloaded``
            after its Retry-After.  transport, headers: passed to ``httpx.Client``.
    """

    def __init__(self, url: str = DEFAULT_URL, *, timeout: float | None = 120.0, retries: int = 3,
                 backoff_s: float = 0.5, retry_overloaded: bool = True, max_retry_wait_s: float = 30.0,
                 headers: Mapping[str, str] | None = None, transport: httpx.BaseTransport | None = None):
        super().__init__(url, timeout, retries, backoff_s, retry_overloaded, max_retry_wait_s)
        self._http = httpx.Client(base_url=self.url, timeout=self._timeout(), headers=headers, transport=transport)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _request(self, method: str, path: str, **kw) -> httpx.Response:
        attempt = 0
        while True:
            try:
                result: Any = self._http.request(method, path, **kw)
            except httpx.HTTPError as e:
                result = e
            what, value = self._outcome(method, path, attempt, result)
            if what == "ok":
                return value
            if what == "raise":
                raise value from (result if isinstance(result, Exception) else None)
            time.sleep(value)
            attempt += 1

    def health(self) -> HealthResponse:
        """GET /healthz."""
        return HealthResponse.model_validate(self._request("GET", "/healthz").json())

    def model_card(self) -> ModelCardResponse:
        """GET /v1/model: identity, quality modes, parameters, the model card and the limits."""
        return ModelCardResponse.model_validate(self._request("GET", "/v1/model").json())

    def wait_ready(self, timeout_s: float = 60.0, interval_s: float = 0.2) -> HealthResponse:
        """Poll /healthz until the service answers (raises ConnectionFailed after ``timeout_s``)."""
        t0 = time.monotonic()
        while True:
            try:
                r = self._http.get("/healthz")
                if r.status_code == 200:
                    return HealthResponse.model_validate(r.json())
            except httpx.HTTPError:
                pass
            if time.monotonic() - t0 > timeout_s:
                raise ConnectionFailed(f"the service at {self.url} did not become ready within {timeout_s} s", 0)
            time.sleep(interval_s)

    def estimate(self, photo: Photo, pixels: Sequence[Sequence[float]] | np.ndarray | None = None, *,
                 outputs: str | Iterable[str] = DEFAULT_OUTPUTS, quality: str | None = None, fit: str = "resize",
                 top_k: int | None = None, encoding: str = "exr") -> EstimateResult:
        """POST /v1/estimate: global lighting, and lighting at ``pixels`` ([(x, y), ...] in the photo's pixels,
        integers at pixel centres). ``outputs`` is a list, a comma-separated string, or ``"all"``."""
        name, data, media = _photo(photo)
        r = self._request("POST", "/v1/estimate", files={"image": (name, data, media)},
                          data=_estimate_form(pixels, outputs, quality, fit, top_k, encoding))
        return EstimateResult.from_json(r.json())

    def render(self, codes: Any = None, **kw) -> RenderResult:
        """POST /v1/render: the codes of an estimate under a new sun. Arguments: :func:`render_request`."""
        req = render_request(codes, **kw)
        r = self._request("POST", "/v1/render", json=_render_json(req))
        return RenderResult.from_json(r.json())


class AsyncClient(_Base):
    """Asynchronous client (``async with AsyncClient(url) as c: await c.estimate(...)``); same API as Client."""

    def __init__(self, url: str = DEFAULT_URL, *, timeout: float | None = 120.0, retries: int = 3,
                 backoff_s: float = 0.5, retry_overloaded: bool = True, max_retry_wait_s: float = 30.0,
                 headers: Mapping[str, str] | None = None, transport: httpx.AsyncBaseTransport | None = None):
        super().__init__(url, timeout, retries, backoff_s, retry_overloaded, max_retry_wait_s)
        self._http = httpx.AsyncClient(base_url=self.url, timeout=self._timeout(), headers=headers,
                                       transport=transport)

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> Self:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.aclose()

    async def _request(self, method: str, path: str, **kw) -> httpx.Response:
        attempt = 0
        while True:
            try:
                result: Any = await self._http.request(method, path, **kw)
            except httpx.HTTPError as e:
                result = e
            what, value = self._outcome(method, path, attempt, result)
            if what == "ok":
                return value
            if what == "raise":
                raise value from (result if isinstance(result, Exception) else None)
            await asyncio.sleep(value)
            attempt += 1

    async def health(self) -> HealthResponse:
        return HealthResponse.model_validate((await self._request("GET", "/healthz")).json())

    async def model_card(self) -> ModelCardResponse:
        return ModelCardResponse.model_validate((await self._request("GET", "/v1/model")).json())

    async def estimate(self, photo: Photo, pixels: Sequence[Sequence[float]] | np.ndarray | None = None, *,
                       outputs: str | Iterable[str] = DEFAULT_OUTPUTS, quality: str | None = None,
                       fit: str = "resize", top_k: int | None = None, encoding: str = "exr") -> EstimateResult:
        name, data, media = _photo(photo)
        r = await self._request("POST", "/v1/estimate", files={"image": (name, data, media)},
                                data=_estimate_form(pixels, outputs, quality, fit, top_k, encoding))
        return await asyncio.to_thread(EstimateResult.from_json, r.json())

    async def render(self, codes: Any = None, **kw) -> RenderResult:
        req = render_request(codes, **kw)
        r = await self._request("POST", "/v1/render", json=_render_json(req))
        return await asyncio.to_thread(RenderResult.from_json, r.json())
