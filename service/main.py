"""The FastAPI app: ``create_app(settings)``, the lifespan that loads the models once, and the error mapping.

Errors are JSON ``{"error": kind, "detail": message}`` (schemas.ErrorResponse):
bad input (undecodable image, pixel out of range, codes of the wrong length, a field given twice, an answer over
``max_response_bytes``, ...) -> 422; body larger than ``max_body_bytes`` -> 413; headers or body not received in
time -> 408 and headers over ``max_header_bytes`` -> 431 (both close the connection); a body that cannot be parsed
at all (broken multipart, non-UTF-8 JSON) -> 400;
unknown route -> 404; an Accept that cannot be met -> 406; all inference slots and queue
places busy -> 503 with ``Retry-After``. A 500 means a bug, never bad input.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
from contextlib import asynccontextmanager

import anyio.to_thread
import torch
from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from model import __version__
from model.errors import InputError
from service.encoding import json_safe
from service.gate import InferenceGate, Overloaded, inference_gate
from service.inference import Engine, load_models
from service.routers import demo, edits, health, lighting
from service.schemas import ErrorResponse
from service.settings import Settings, get_settings

__all__ = ["create_app", "limits_text", "BodyLimitMiddleware"]

log = logging.getLogger("urbanlight.service")

_KINDS = {400: "bad_request", 404: "not_found", 405: "method_not_allowed", 406: "not_acceptable",
          408: "request_timeout", 413: "body_too_large", 431: "headers_too_large", 415: "unsupported_media_type", 422: "invalid_input", 503: "overloaded"}


def _error(status: int, detail, kind: str | None = None, headers: dict | None = None, **extra) -> JSONResponse:
    body = {"error": kind or _KINDS.get(status, "error"), "detail": detail, **extra}
    return JSONResponse(json_safe(body), status_code=status, headers=headers)


class BodyLimitMiddleware:
    """431 for a request line plus headers over ``max_header_bytes``; 413 for request bodies over ``max_bytes`` (by
    Content-Length up front, else while the body streams in); 408 for a body not received in full within
    ``timeout_s`` of the headers. Each of these answers closes the connection.
    """

    def __init__(self, app: ASGIApp, max_bytes: int, timeout_s: float | None = None,
                 max_header_bytes: int | None = None):
        self.app = app
        self.max_bytes = max_bytes
        self.timeout_s = timeout_s
        self.max_header_bytes = max_header_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        if self.max_header_bytes is not None:
            head = len(scope.get("raw_path") or b"") + len(scope.get("query_string") or b"") + sum(
                len(k) + len(v) + 4 for k, v in scope.get("headers", []))
            if head > self.max_header_bytes:
                await _error(431, f"request line and headers of about {head} bytes exceed the limit of "
                                  f"{self.max_header_bytes} bytes", headers={"Connection": "close"})(
                    scope, receive, send)
                return
        limit = self.max_bytes
        for k, v in scope.get("headers", []):
            if k == b"content-length":
                try:
                    n = int(v)
                except ValueError:
                    n = -1
                if n > limit:
                    await _error(413, f"request body of {n} bytes exceeds the limit of {limit} bytes",
                                 headers={"Connection": "close"})(scope, receive, send)
                    return
        seen = 0
        done = False
        loop = asyncio.get_running_loop()
        deadline = None if self.timeout_s is None else loop.time() + self.timeout_s

        async def limited() -> Message:
            nonlocal seen, done
            if done or deadline is None:
                msg = await receive()
            else:
                try:
                    async with asyncio.timeout_at(deadline):
                        msg = await receive()
                except TimeoutError:
                    # An HTTPException raised while FastAPI reads the body is passed on to the handlers.
                    raise StarletteHTTPException(408, f"request body not received within {self.timeout_s:g} s",
                                                 headers={"Connection": "close"}) from None
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:
                    raise StarletteHTTPException(413, f"request body exceeds the limit of {limit} bytes",
                                                 headers={"Connection": "close"})
                done = not msg.get("more_body", False)
            return msg

        await self.app(scope, limited, send)


_FILE_FIELDS = {"image"}


def _plain_message(msg: str, loc: list[str]) -> str:
    """A validation message in the API's words: no Python type or class names, at most 200 characters."""
    if "UploadFile" in msg or (loc and loc[0] in _FILE_FIELDS and "<class" in msg):
        return "expected a file: a multipart part with a filename (-F image=@photo.jpg)"
    msg = re.sub(r",?\s*received:\s*<class '[^']*'>", "", msg)
    msg = re.sub(r"<class '[^']*'>", "a value", msg)
    msg = re.sub(r"\s+or instance of \w+", "", msg)
    msg = msg.removeprefix("Value error, ")
    return msg[:200]


def _loc_part(p) -> str:
    """One part of an error location (a field name may be the client's own: escaped, at most 40 characters)."""
    text = str(p)
    short = json.dumps(text[:40], ensure_ascii=True)[1:-1]
    return short if len(text) <= 40 else f"{short}... ({len(text)} characters)"


def _validation_detail(exc: RequestValidationError) -> tuple[str, list[dict]]:
    errors = []
    for e in exc.errors():
        loc = [_loc_part(p) for p in e.get("loc", ()) if p not in ("body", "query", "header", "form")]
        errors.append({"loc": loc, "msg": _plain_message(str(e.get("msg", "")), loc),
                       "type": str(e.get("type", ""))})
    msg = "; ".join(f"{'.'.join(e['loc']) or 'request'}: {e['msg']}" for e in errors) or "invalid request"
    return msg, errors


def limits_text(s: Settings) -> str:
    """The limits of this server as Markdown for the OpenAPI description (also in ``GET /v1/model``)."""
    return (f"**Limits of this server** (settings `URBANLIGHT_*`, also in `GET /v1/model`): request body at most "
            f"{s.max_body_bytes} bytes (else 413 `body_too_large`); decoded image at most {s.max_image_pixels} "
            f"pixels, width x height, and an aspect ratio of at most {s.max_aspect_ratio:g}:1 (else 422, decided on "
            f"the header before decoding); at most {s.max_pixels_per_request} pixel positions per `/v1/estimate` "
            f"and local codes per `/v1/render` (else 422); answers of at most {s.max_response_bytes} bytes, "
            f"estimated from the pixels and outputs before any work (else 422 naming `max_response_bytes`); "
            f"{s.max_concurrency} inference(s) at once with {s.queue_size} more waiting at most "
            f"{s.queue_timeout_s:g} s (else 503 `overloaded` with `Retry-After`). Connections: request line and "
            f"headers within {s.header_timeout_s:g} s and {s.max_header_bytes} bytes (else 408 / 431, closed), the "
            f"body within {s.body_timeout_s:g} s of them (else 408, closed), idle keep-alive closed after "
            f"{s.keep_alive_timeout_s:g} s, a client that reads nothing of its answer for {s.send_timeout_s:g} s "
            "is disconnected. No field names a file: uploads are bytes, `quality` is one of the modes of "
            "`GET /v1/model`, and JSON bodies refuse unknown fields. An empty form field counts as absent.")


def create_app(settings: Settings | None = None) -> FastAPI:
    """The service app; the models of ``settings`` are loaded once, when the lifespan starts."""
    settings = settings if settings is not None else get_settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if settings.torch_threads:
            torch.set_num_threads(settings.torch_threads)
        app.state.engine = Engine(settings, load_models(settings))
        app.state.gate = InferenceGate.from_settings(settings)  # created in the serving event loop
        # Plain-def routes run in anyio's threadpool; the gate keeps queued inference requests out of it, and the
        # limit leaves room for every admitted request plus cheap routes anyway.
        limiter = anyio.to_thread.current_default_thread_limiter()
        limiter.total_tokens = max(limiter.total_tokens, settings.max_concurrency + settings.queue_size + 16)
        log.info("urbanlight service ready: qualities %s", list(app.state.engine.models))
        yield
        app.state.engine = None

    app = FastAPI(
        title="urbanlight",
        version=__version__,
        description="Spatially-varying outdoor lighting from one urban photo (SOLD-Net re-implementation). "
                    "Frame, units and pixel conventions: see the schemas and SPEC §2.\n\n" + limits_text(settings),
        lifespan=lifespan,
        responses={400: {"model": ErrorResponse, "description": "Malformed body (not parseable as JSON or multipart)"},
                   408: {"model": ErrorResponse, "description": "Body not received within body_timeout_s"},
                   413: {"model": ErrorResponse, "description": f"Body over {settings.max_body_bytes} bytes"},
                   422: {"model": ErrorResponse, "description": "Invalid input, named in `detail`"},
                   503: {"model": ErrorResponse, "description": "Inference queue full; retry after Retry-After s"}},
    )
    app.state.settings = settings
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes, timeout_s=settings.body_timeout_s,
                       max_header_bytes=settings.max_header_bytes)

    @app.exception_handler(InputError)
    async def _input_error(request: Request, exc: InputError) -> JSONResponse:
        return _error(422, str(exc), "invalid_input")

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        msg, errors = _validation_detail(exc)
        return _error(422, msg, "invalid_request", errors=errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return _error(exc.status_code, exc.detail, headers=getattr(exc, "headers", None))

    @app.exception_handler(Overloaded)
    async def _overloaded(request: Request, exc: Overloaded) -> JSONResponse:
        return _error(503, str(exc), "overloaded", headers={"Retry-After": str(exc.retry_after_s)})

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _error(500, "internal error (a bug, not your input); see the server log", "internal")

    # Inference routes queue on the event loop (service/gate.py) after their body is read, not in worker threads.
    gated = [Depends(inference_gate, scope="function")]
    app.include_router(lighting.router, dependencies=gated)
    app.include_router(edits.router, dependencies=gated)
    app.include_router(health.router)
    app.include_router(demo.router)
    return app
