"""Fixtures of the service tests: a random `tiny` checkpoint, one app for the session, test images."""

from __future__ import annotations

import io
import json
import math

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from model import LightingModel
from service.main import create_app
from service.settings import Settings

IMG_W, IMG_H = 400, 300


def png_bytes(w: int = IMG_W, h: int = IMG_H, seed: int = 0, fmt: str = "PNG") -> bytes:
    """A photo-like test image: a bright sky band over a darker textured ground."""
    rng = np.random.default_rng(seed)
    a = np.zeros((h, w, 3), dtype=np.float32)
    a[: h // 3] = [0.55, 0.7, 0.95]
    a[h // 3:] = [0.35, 0.32, 0.3]
    a += rng.normal(0, 0.05, a.shape).astype(np.float32)
    buf = io.BytesIO()
    Image.fromarray((np.clip(a, 0, 1) * 255).astype(np.uint8)).save(buf, format=fmt)
    return buf.getvalue()


def assert_all_finite(obj, path: str = "$") -> None:
    """Every float in a decoded JSON document is finite."""
    if isinstance(obj, float):
        assert math.isfinite(obj), f"non-finite float at {path}"
    elif isinstance(obj, dict):
        for k, v in obj.items():
            assert_all_finite(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            assert_all_finite(v, f"{path}[{i}]")


def strict_json(resp) -> dict:
    """Parse a response body refusing NaN/Infinity literals (what a strict client would do)."""
    def bad(c):
        raise AssertionError(f"non-standard JSON constant {c}")

    return json.loads(resp.content, parse_constant=bad)


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("weights") / "urbanlight-tiny-random.pt"
    LightingModel.build("tiny", seed=0).save(path, {"name": "urbanlight-tiny-test"})
    return path


@pytest.fixture(scope="session")
def settings(checkpoint) -> Settings:
    return Settings(weights=checkpoint, max_body_bytes=3_000_000, max_image_pixels=4_000_000,
                    max_pixels_per_request=16, max_concurrency=1, queue_size=4, cache_size=8,
                    extra_qualities={"fast": "preset:tiny"})


@pytest.fixture(scope="session")
def client(settings):
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture(scope="session")
def image() -> bytes:
    return png_bytes()


@pytest.fixture(scope="session")
def full(client, image) -> dict:
    """One estimate with every output, shared by the tests that only read it."""
    r = client.post("/v1/estimate", files={"image": ("photo.png", image, "image/png")},
                    data={"pixels": "[[10, 20], [399.5, 299.5], [-0.5, -0.5], [200, 150]]",
                          "outputs": "global,local,visibility,sh,previews,sky_dome,panoramas"})
    assert r.status_code == 200, r.text
    return strict_json(r)


@pytest.fixture(scope="session")
def post(client, image):
    """post(image=None, headers=None, **form) -> response of /v1/estimate (default: the session image)."""
    def _post(img: bytes | None = None, headers: dict | None = None, **form):
        return client.post("/v1/estimate", files={"image": ("photo.png", image if img is None else img, "image/png")},
                           data=form, headers=headers)

    return _post


def read_exr(data: bytes | str, tmp_dir) -> tuple[np.ndarray, dict]:
    """Decode EXR bytes (or base64) with the OpenEXR reader itself: ((H, W, 3) array, header)."""
    import base64
    import tempfile

    import OpenEXR

    if isinstance(data, str):
        data = base64.b64decode(data, validate=True)
    with tempfile.NamedTemporaryFile(suffix=".exr", dir=tmp_dir, delete=False) as f:
        f.write(data)
    with OpenEXR.File(f.name, separate_channels=True) as e:
        ch = e.channels()
        assert set(ch) == {"R", "G", "B"}, sorted(ch)
        rgb = np.stack([np.asarray(ch[c].pixels) for c in "RGB"], axis=-1)
        return rgb, dict(e.header())


class Helpers:
    read_exr = staticmethod(read_exr)
    png_bytes = staticmethod(png_bytes)
    assert_all_finite = staticmethod(assert_all_finite)
    strict_json = staticmethod(strict_json)


@pytest.fixture(scope="session")
def h() -> type[Helpers]:
    """Helper functions (png_bytes, assert_all_finite, strict_json) without importing conftest."""
    return Helpers
