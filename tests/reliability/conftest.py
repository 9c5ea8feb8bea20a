"""Fixtures of the reliability tests (issue 7): the service app of tests/service, models, hostile images.

The service fixtures (``client``, ``post``, ``image``, ``settings``, ``checkpoint``, ``h``) are those of
``tests/service/conftest.py``, imported so both suites exercise the same app and limits (16 pixels, 3 MB bodies,
4 MP images).
"""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest
from PIL import Image

from tests.service.conftest import checkpoint, client, h, image, post, settings  # noqa: F401  (fixtures)

RENDER_BODY = {"sky_code": [0.0] * 16, "sun_code": [0.0] * 45, "sun": None}
"""The smallest valid /v1/render body."""


def encode(im: Image.Image, fmt: str = "PNG", **kw) -> bytes:
    """The bytes of ``im`` saved as ``fmt``."""
    buf = io.BytesIO()
    im.save(buf, format=fmt, **kw)
    return buf.getvalue()


def photo(width: int = 64, height: int = 48, mode: str = "RGB", seed: int = 0) -> Image.Image:
    """A small random-ish picture in any Pillow mode (converted from an RGB gradient with noise)."""
    rng = np.random.default_rng(seed)
    a = np.linspace(0, 255, width)[None, :, None] * np.ones((height, 1, 3)) * [1.0, 0.6, 0.3]
    a = np.clip(a + rng.normal(0, 20, a.shape), 0, 255).astype(np.uint8)
    return Image.fromarray(a, "RGB").convert(mode)


def json_floats(obj):
    """Every float in decoded JSON (recursively), for finiteness checks."""
    if isinstance(obj, float):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from json_floats(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from json_floats(v)


def assert_json_error(r, status: int | tuple[int, ...], *needles: str) -> dict:
    """A JSON ``{"error", "detail"}`` answer with this status whose detail names every needle (case-insensitive)."""
    statuses = (status,) if isinstance(status, int) else status
    assert r.status_code in statuses, f"{r.status_code}: {r.text[:400]}"
    assert r.headers["content-type"].startswith("application/json"), r.headers["content-type"]
    j = r.json()
    assert set(j) >= {"error", "detail"}, j
    detail = json.dumps(j["detail"]).lower()
    for n in needles:
        assert n.lower() in detail, f"{n!r} not in {j['detail']!r}"
    return j


def assert_clean_200(r) -> dict:
    """A 200 JSON answer whose every float is finite (a strict parser refuses NaN/Infinity literals)."""
    assert r.status_code == 200, r.text[:400]

    def bad(c):
        raise AssertionError(f"non-standard JSON constant {c}")

    j = json.loads(r.content, parse_constant=bad)
    assert all(math.isfinite(v) for v in json_floats(j))
    return j


@pytest.fixture(scope="session")
def render(client):  # noqa: F811
    """render(**changes) -> response of /v1/render for RENDER_BODY updated with the changes (``...`` drops a key)."""
    def _render(headers: dict | None = None, **changes):
        body = {k: v for k, v in {**RENDER_BODY, **changes}.items() if v is not ...}
        return client.post("/v1/render", json=body, headers=headers)

    return _render
