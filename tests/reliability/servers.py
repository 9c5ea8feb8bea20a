"""Real servers on 127.0.0.1 for the connection tests: the app under ``service.server``'s limits, in a thread or in
a child process (``python -m service``: its own interpreter, so a probe measures the server and not the test)."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[2]


@contextlib.contextmanager
def thread_server(settings) -> Iterator[tuple[str, int]]:
    """``create_app(settings)`` served by uvicorn with :func:`service.server.uvicorn_config` in a thread;
    yields (host, port)."""
    import uvicorn

    from service.main import create_app
    from service.server import uvicorn_config

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    cfg = uvicorn_config(create_app(settings), settings, port=port, log_level="warning", lifespan="on",
                         access_log=False)
    server = uvicorn.Server(cfg)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    t0 = time.monotonic()
    while not server.started:
        if not thread.is_alive() or time.monotonic() - t0 > 60:
            raise RuntimeError("the test server did not start")
        time.sleep(0.05)
    try:
        yield "127.0.0.1", port
    finally:
        server.should_exit = True
        thread.join(timeout=30)
        sock.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def process_server(env: dict[str, str], timeout_s: float = 120.0) -> Iterator[tuple[str, int]]:
    """``python -m service --random-weights`` in a child process with ``URBANLIGHT_*`` settings from ``env``;
    yields (url, pid) once /healthz answers, and stops it afterwards."""
    port = free_port()
    full_env = {**os.environ, **env,
                "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    proc = subprocess.Popen([sys.executable, "-m", "service", "--host", "127.0.0.1", "--port", str(port),
                             "--random-weights", "--preset", "tiny", "--log-level", "warning"],
                            cwd=ROOT, env=full_env)
    url = f"http://127.0.0.1:{port}"
    try:
        t0 = time.monotonic()
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"the server exited with status {proc.returncode}")
            try:
                if httpx.get(url + "/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() - t0 > timeout_s:
                raise RuntimeError("the server did not answer /healthz")
            time.sleep(0.2)
        yield url, proc.pid
    finally:
        proc.terminate()
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
