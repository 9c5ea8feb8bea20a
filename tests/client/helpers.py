"""Shared by tests/client, tests/cli and tests/demo: a real service on a free loopback port, test photos.

``live_server(settings)`` runs uvicorn in a thread on a socket bound to 127.0.0.1:0 (no port race) and yields its
base URL; the app is the real ``create_app`` with a random ``tiny`` model unless other settings are given.
"""

from __future__ import annotations

import contextlib
import io
import socket
import threading
import time
from collections.abc import Iterator

import numpy as np
from PIL import Image, ImageDraw, ImageFilter

__all__ = ["live_server", "random_settings", "street_photo", "photo_bytes"]


def random_settings(**overrides):
    """Service settings with a random ``tiny`` model (seed 0), small limits for tests."""
    from service.settings import Settings

    base = {"random_weights": True, "preset": "tiny", "seed": 0, "max_body_bytes": 3_000_000,
            "max_pixels_per_request": 16, "max_concurrency": 1, "queue_size": 8, "cache_size": 8}
    base.update(overrides)
    return Settings(**base)


@contextlib.contextmanager
def live_server(settings=None, timeout_s: float = 120.0) -> Iterator[str]:
    """Serve ``create_app(settings)`` with uvicorn in a background thread; yields ``http://127.0.0.1:PORT``."""
    import uvicorn

    from service.main import create_app

    app = create_app(settings if settings is not None else random_settings())
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="on", access_log=False))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name=f"uvicorn-{port}", daemon=True)
    thread.start()
    t0 = time.monotonic()
    while not server.started:
        if not thread.is_alive():
            raise RuntimeError("the test server stopped during start-up (see the log above)")
        if time.monotonic() - t0 > timeout_s:
            raise RuntimeError(f"the test server did not start within {timeout_s} s")
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30)
        sock.close()


def street_photo(w: int = 640, h: int = 480, seed: int = 0) -> Image.Image:
    """A synthetic street scene: sky, two rows of facades in perspective, a road with a cast shadow."""
    rng = np.random.default_rng(seed)
    vx, vy = w * (0.5 + 0.08 * rng.uniform(-1, 1)), h * 0.42
    # sky gradient
    t = np.linspace(0, 1, h)[:, None, None]
    sky = (1 - t) * np.array([70, 130, 215]) + t * np.array([190, 215, 240])
    im = Image.fromarray(np.broadcast_to(sky, (h, w, 3)).astype(np.uint8).copy())
    d = ImageDraw.Draw(im)
    ground = [(0, h), (w, h), (vx, vy)]
    d.polygon([(0, vy), (w, vy), (w, h), (0, h)], fill=(120, 118, 112))           # pavement
    d.polygon([(w * 0.2, h), (w * 0.8, h), (vx, vy)], fill=(78, 78, 82))         # road
    left_top, right_top = h * (0.02 + 0.1 * rng.uniform()), h * (0.08 + 0.1 * rng.uniform())
    d.polygon([(0, left_top), (vx - 8, vy - 40), (vx - 8, vy + 2), (0, h * 0.86)], fill=(196, 150, 112))
    d.polygon([(w, right_top), (vx + 8, vy - 46), (vx + 8, vy + 2), (w, h * 0.86)], fill=(120, 100, 95))
    # windows on both facades (perspective-ish grid)
    for side in (-1, 1):
        x_edge = 0 if side < 0 else w
        top = left_top if side < 0 else right_top
        for i in range(6):
            f0, f1 = i / 6, (i + 0.55) / 6
            xa, xb = x_edge + (vx - x_edge) * f0 * 0.9, x_edge + (vx - x_edge) * f1 * 0.9
            for j in range(5):
                g0, g1 = 0.1 + j * 0.15, 0.18 + j * 0.15

                def y_at(f, g, top=top):
                    yt = top + (vy - 40 - top) * f
                    yb = h * 0.86 + (vy - h * 0.86) * f
                    return yt + (yb - yt) * g

                d.polygon([(xa, y_at(f0, g0)), (xb, y_at(f1, g0)), (xb, y_at(f1, g1)), (xa, y_at(f0, g1))],
                          fill=(60, 70, 85) if side > 0 else (90, 100, 120))
    # cast shadow of the right row across the road
    d.polygon([(w * 0.55, h), (w, h), (w, h * 0.86), (vx + 8, vy + 2)], fill=(70, 68, 66))
    del ground
    im = im.filter(ImageFilter.GaussianBlur(0.6))
    noise = rng.normal(0, 3.0, (h, w, 3))
    return Image.fromarray(np.clip(np.asarray(im, dtype=np.float64) + noise, 0, 255).astype(np.uint8))


def photo_bytes(w: int = 640, h: int = 480, seed: int = 0, fmt: str = "PNG") -> bytes:
    buf = io.BytesIO()
    street_photo(w, h, seed).save(buf, format=fmt)
    return buf.getvalue()
