"""Slow and idle clients are cut off (issue 27): a real uvicorn server on 127.0.0.1 under service.server's limits,
set short here (headers 1 s, body 1.5 s, keep-alive 1 s, send 1.5 s) so that each test takes a few seconds.

Each test talks raw HTTP/1.1 over a socket, as a hostile client would: headers trickled a byte at a time, a body
that stops half-way, a connection left idle, headers over the size limit, an answer never read.
"""

from __future__ import annotations

import json
import socket
import time

import pytest

from tests.client.helpers import random_settings
from tests.reliability.servers import thread_server

HEADER_S, BODY_S, KEEP_ALIVE_S, SEND_S = 1.0, 1.5, 1.0, 1.5


@pytest.fixture(scope="module")
def server():
    s = random_settings(header_timeout_s=HEADER_S, body_timeout_s=BODY_S, keep_alive_timeout_s=KEEP_ALIVE_S,
                        send_timeout_s=SEND_S, max_header_bytes=8192, max_pixels_per_request=64,
                        max_response_bytes=64 * 2**20)
    with thread_server(s) as addr:
        yield addr


def connect(addr, rcvbuf: int | None = None) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    if rcvbuf:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.settimeout(10)
    s.connect(addr)
    return s


def read_until_closed(s: socket.socket, limit_s: float = 10.0) -> tuple[bytes, float]:
    """Everything the server sends until it closes the connection, and the seconds that took."""
    t0 = time.monotonic()
    data = b""
    while time.monotonic() - t0 < limit_s:
        try:
            chunk = s.recv(65536)
        except ConnectionResetError:
            break
        if not chunk:
            break
        data += chunk
    return data, time.monotonic() - t0


def status_and_json(data: bytes) -> tuple[int, dict]:
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body) if body else {}


def test_trickled_headers_get_408_and_closed(server):
    s = connect(server)
    t0 = time.monotonic()
    s.sendall(b"GET /healthz HTTP/1.1\r\n")
    sent_until_cut = 0
    for ch in b"Host: 127.0.0.1\r\nX-Slow: " + b"a" * 40:
        try:
            s.sendall(bytes([ch]))
        except (BrokenPipeError, ConnectionResetError):
            break
        sent_until_cut += 1
        time.sleep(0.1)
        if time.monotonic() - t0 > HEADER_S + 1.5:
            break
    data, _ = read_until_closed(s)
    elapsed = time.monotonic() - t0
    status, body = status_and_json(data)
    assert status == 408 and body["error"] == "request_timeout" and "headers" in body["detail"], data[:200]
    assert HEADER_S - 0.1 <= elapsed < HEADER_S + 2.0, elapsed


def test_silent_connection_is_closed(server):
    s = connect(server)
    data, elapsed = read_until_closed(s)
    assert data == b"" and elapsed < HEADER_S + 1.5, (data[:100], elapsed)


@pytest.mark.parametrize("path", ["/v1/estimate", "/v1/render"])
def test_half_sent_body_gets_408_and_closed(server, path):
    s = connect(server)
    ctype = b"multipart/form-data; boundary=xyz" if path == "/v1/estimate" else b"application/json"
    s.sendall(b"POST " + path.encode() + b" HTTP/1.1\r\nHost: x\r\nContent-Type: " + ctype +
              b"\r\nContent-Length: 100000\r\n\r\n" + (b"--xyz\r\n" if path == "/v1/estimate" else b'{"sky_code": ['))
    t0 = time.monotonic()
    data, _ = read_until_closed(s)
    elapsed = time.monotonic() - t0
    status, body = status_and_json(data)
    assert status == 408 and body["error"] == "request_timeout" and "body" in body["detail"], data[:300]
    assert BODY_S - 0.1 <= elapsed < BODY_S + 2.0, elapsed


def test_trickled_body_gets_408(server):
    s = connect(server)
    s.sendall(b"POST /v1/render HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 5000\r\n"
              b"\r\n[")
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < BODY_S + 2.5:
            s.sendall(b"0,")
            time.sleep(0.2)
    except (BrokenPipeError, ConnectionResetError):
        pass
    data, _ = read_until_closed(s)
    assert status_and_json(data)[0] == 408, data[:300]


def test_body_nobody_reads_does_not_hold_the_connection(server):
    """A GET whose body trickles on after its answer: closed by the protocol's body backstop."""
    s = connect(server)
    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nContent-Length: 100000\r\n\r\nab")
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < BODY_S + 3.5:
            s.sendall(b"x")
            time.sleep(0.2)
    except (BrokenPipeError, ConnectionResetError):
        pass
    data, _ = read_until_closed(s, 3.0)
    elapsed = time.monotonic() - t0
    assert data.startswith(b"HTTP/1.1 200"), data[:100]
    assert elapsed < BODY_S + 4.5, elapsed


def test_idle_keep_alive_is_closed(server):
    s = connect(server)
    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
    t0 = time.monotonic()
    data, _ = read_until_closed(s)
    elapsed = time.monotonic() - t0
    assert data.startswith(b"HTTP/1.1 200") and b'"status":"ok"' in data, data[:200]
    assert KEEP_ALIVE_S - 0.1 <= elapsed < KEEP_ALIVE_S + 1.5, elapsed


def test_keep_alive_still_serves_prompt_clients(server):
    """Requests that arrive in time are served one after the other on one connection."""
    s = connect(server)
    for _ in range(3):
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        data = b""
        while b'"cached_images"' not in data:
            data += s.recv(65536)
        assert data.startswith(b"HTTP/1.1 200")
        time.sleep(KEEP_ALIVE_S / 3)


@pytest.mark.parametrize("trickle", [False, True], ids=["one-write", "in-pieces"])
def test_oversized_headers_are_refused(server, trickle):
    """Over max_header_bytes (8192 here): 431 when the head arrives whole, uvicorn's 400 when it is still
    incomplete past the limit; the connection is closed either way."""
    s = connect(server)
    head = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: " + b"a" * 20000 + b"\r\n\r\n"
    try:
        if trickle:
            for i in range(0, len(head), 4096):
                s.sendall(head[i:i + 4096])
                time.sleep(0.05)
        else:
            s.sendall(head)
    except (BrokenPipeError, ConnectionResetError):
        pass
    data, elapsed = read_until_closed(s)
    assert data.startswith(b"HTTP/1.1 400" if trickle else b"HTTP/1.1 431") and elapsed < 2.0, data[:200]


def test_client_that_never_reads_is_dropped():
    """Writing paused (the client reads nothing, its socket buffers are full) for send_timeout_s: the connection is
    aborted; writing that resumes in time cancels the deadline. The protocol on a stub transport, in a loop."""
    import asyncio

    from service.server import protocol_for
    from service.settings import Settings

    class Transport:
        aborted = closed = False

        def get_extra_info(self, name, default=None):
            return {"peername": ("127.0.0.1", 5), "sockname": ("127.0.0.1", 8000)}.get(name, default)

        def is_closing(self):
            return self.aborted or self.closed

        def abort(self):
            self.aborted = True

        def close(self):
            self.closed = True

        def write(self, data):
            pass

        def pause_reading(self):
            pass

        def resume_reading(self):
            pass

    async def run() -> tuple[bool, bool]:
        import uvicorn
        from uvicorn.server import ServerState

        settings = Settings(random_weights=True, send_timeout_s=0.3, header_timeout_s=30)
        cfg = uvicorn.Config(lambda *a: None, http=protocol_for(settings))
        cfg.load()
        outcome = []
        for resume in (True, False):
            proto = cfg.http_protocol_class(cfg, ServerState(), {}, asyncio.get_running_loop())
            t = Transport()
            proto.connection_made(t)
            proto.pause_writing()
            await asyncio.sleep(0.1)
            if resume:
                proto.resume_writing()
            await asyncio.sleep(0.4)
            outcome.append(t.aborted)
            proto.connection_lost(None)
        return tuple(outcome)

    resumed, stuck = asyncio.run(run())
    assert not resumed and stuck
