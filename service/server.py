"""Serving the app with uvicorn under the connection limits of the settings: slow and idle clients are cut off.

uvicorn's own h11 protocol closes an idle keep-alive connection after ``timeout_keep_alive`` but waits for ever for a
request line and headers that trickle in, for a body that never ends, and for a client that never reads its answer.
:class:`GuardedH11Protocol` adds, per connection:

- **headers**: the request line and headers must arrive within ``header_timeout_s`` of the connection opening, or
  of the first byte after the previous answer (idle time before that byte is ``keep_alive_timeout_s``'s); else a
  JSON 408 and the connection is closed (without a 408 when the client sent nothing at all);
- **body**: a backstop of ``body_timeout_s`` + 1 s from the headers to the end of the body; the app answers 408
  first when it is the one reading (``service.main.BodyLimitMiddleware``), the protocol closes connections whose
  body nobody reads (a trickling body after the answer);
- **answer**: a client that stops reading is disconnected once writing has been paused for ``send_timeout_s``;
- **header size**: at most ``max_header_bytes`` (h11's limit on an incomplete event; beyond it uvicorn's 400).

``serve`` (``python -m service``, ``urbanlight serve``) and the tests start servers through :func:`uvicorn_config`.
"""

from __future__ import annotations

import asyncio
import json

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.settings import Settings

__all__ = ["GuardedH11Protocol", "protocol_for", "uvicorn_options", "uvicorn_config", "serve", "timeout_response"]


def timeout_response(detail: str) -> bytes:
    """A complete HTTP/1.1 408 answer (JSON body, ``Connection: close``) as bytes on the wire."""
    body = json.dumps({"error": "request_timeout", "detail": detail}).encode()
    head = (f"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\nconnection: close\r\n"
            f"content-length: {len(body)}\r\n\r\n").encode("ascii")
    return head + body


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with header, body and send deadlines (see the module docstring)."""

    header_timeout_s: float = 10.0
    body_timeout_s: float = 30.0
    send_timeout_s: float = 30.0

    def connection_made(self, transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._deadline: asyncio.TimerHandle | None = None
        self._deadline_for: str | None = None
        self._send_timer: asyncio.TimerHandle | None = None
        self._got_bytes = False
        self._arm("head", self.header_timeout_s)

    # ---------------------------------------------------------------------------------------------- timers
    def _arm(self, what: str, seconds: float) -> None:
        self._disarm()
        self._deadline_for = what
        self._deadline = self.loop.call_later(seconds, self._expired, what)

    def _disarm(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
        self._deadline = None
        self._deadline_for = None

    def _track(self) -> None:
        """Arm the deadline that fits the connection's state now."""
        theirs = self.conn.their_state
        if theirs is h11.IDLE:
            if self._got_bytes and self._deadline_for != "head":
                self._arm("head", self.header_timeout_s)
        elif theirs is h11.SEND_BODY:
            if self._deadline_for != "body":
                self._arm("body", self.body_timeout_s + 1.0)
        elif self._deadline_for is not None:
            self._disarm()

    def _expired(self, what: str) -> None:
        self._deadline = None
        self._deadline_for = None
        if self.transport.is_closing():
            return
        cycle = self.cycle
        if what == "head":
            if self._got_bytes:
                self.transport.write(timeout_response(
                    f"request line and headers not received within {self.header_timeout_s:g} s"))
        elif cycle is not None and not cycle.response_complete:
            if cycle.response_started:  # the app is answering: it owns the connection until it is done
                return
            cycle.disconnected = True
            cycle.message_event.set()
            self.transport.write(timeout_response(f"request body not received within {self.body_timeout_s:g} s"))
        self.logger.info("closing a connection: %s deadline passed", what)
        self.transport.close()

    # ---------------------------------------------------------------------------------------------- events
    def data_received(self, data: bytes) -> None:
        if data:
            if self.conn.their_state is h11.IDLE and not self._got_bytes:
                self._got_bytes = True
                self._arm("head", self.header_timeout_s)
        super().data_received(data)
        if not self.transport.is_closing():
            self._track()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if self.transport.is_closing():
            return
        if self.conn.their_state is h11.IDLE:  # next request: idle time is the keep-alive timer's
            self._got_bytes = False
            self._disarm()
        else:
            self._track()

    def pause_writing(self) -> None:
        super().pause_writing()
        if self._send_timer is None:
            self._send_timer = self.loop.call_later(self.send_timeout_s, self._send_expired)

    def resume_writing(self) -> None:
        super().resume_writing()
        if self._send_timer is not None:
            self._send_timer.cancel()
            self._send_timer = None

    def _send_expired(self) -> None:
        self._send_timer = None
        if not self.transport.is_closing():
            self.logger.info("closing a connection: its client read nothing for %g s", self.send_timeout_s)
            self.transport.abort()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        if self._send_timer is not None:
            self._send_timer.cancel()
            self._send_timer = None
        super().connection_lost(exc)


def protocol_for(settings: Settings) -> type[GuardedH11Protocol]:
    """The protocol class with the deadlines of ``settings``."""
    return type("GuardedH11Protocol", (GuardedH11Protocol,), {
        "header_timeout_s": float(settings.header_timeout_s), "body_timeout_s": float(settings.body_timeout_s),
        "send_timeout_s": float(settings.send_timeout_s)})


def uvicorn_options(settings: Settings) -> dict:
    """The keyword arguments of ``uvicorn.run`` / ``uvicorn.Config`` that carry the connection limits."""
    return {"http": protocol_for(settings), "timeout_keep_alive": settings.keep_alive_timeout_s,
            "h11_max_incomplete_event_size": settings.max_header_bytes}


def uvicorn_config(app, settings: Settings, host: str = "127.0.0.1", port: int = 8000, **kw) -> uvicorn.Config:
    """uvicorn's configuration for ``app`` under the connection limits of ``settings``."""
    return uvicorn.Config(app, host=host, port=port, **uvicorn_options(settings), **kw)


def serve(settings: Settings, host: str = "127.0.0.1", port: int = 8000, log_level: str = "info") -> None:
    """Serve the app of ``settings`` until interrupted: one worker (one model copy per process; scale by replicas)."""
    from service.main import create_app

    uvicorn.run(create_app(settings), host=host, port=port, log_level=log_level, workers=1,
                **uvicorn_options(settings))
