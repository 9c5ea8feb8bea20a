"""service.client against the real app over HTTP: typed results, numpy panoramas, edits, async, errors, retries."""

from __future__ import annotations

import asyncio
import base64
import io
import socket

import httpx
import numpy as np
import pytest
from PIL import Image
from pydantic import ValidationError

from model.exr import exr_from_bytes
from service.client import (
    APIError,
    AsyncClient,
    Client,
    ConnectionFailed,
    EstimateResult,
    RenderResult,
    RequestTimeout,
    codes_from,
    render_request,
)
from service.schemas import EstimateResponse, ModelCardResponse, RenderResponse


@pytest.fixture(scope="module")
def client(server_url):
    with Client(server_url, timeout=120, retries=2, backoff_s=0.05) as c:
        yield c


@pytest.fixture(scope="module")
def est(client, photo) -> EstimateResult:
    return client.estimate(photo, pixels=[(10, 20), (399.5, 299.5)], outputs="all")


class TestEstimate:
    def test_typed_result_with_numpy_panoramas(self, est):
        assert isinstance(est, EstimateResponse) and isinstance(est, EstimateResult)
        assert est.model.random_weights and est.image.width == 400 and est.image.height == 300
        assert len(est.global_.sky_code) == 16 and len(est.global_.sun_code) == 45
        assert est.sky_dome.shape == (32, 128, 3) and est.sky_dome.dtype == np.float32
        assert len(est.panoramas) == 2
        for pano, px in zip(est.panoramas, est.pixels):
            assert pano.shape == (64, 128, 3) and pano.dtype == np.float32 and np.isfinite(pano).all()
            # the arrays are exactly the service's EXR files, decoded
            np.testing.assert_array_equal(pano, exr_from_bytes(base64.b64decode(px.panorama_exr)))
            assert px.visibility_class in {"lit", "shadowed", "uncertain"}
        assert est.visibility_map.shape == (240, 320) and 0.0 <= est.visibility_map.min() <= est.visibility_map.max() <= 1.0
        assert est.pixels[0].sh is not None and est.pixels[0].previews is not None

    def test_dump_is_the_api_shape(self, est):
        d = est.model_dump(mode="json", by_alias=True)
        assert {"sky_dome", "panoramas", "visibility_map"}.isdisjoint(d)
        assert d["global"]["sky_code"] == est.global_.sky_code
        assert EstimateResponse.model_validate(d).pixels[1].x == 399.5

    def test_photo_as_path_array_and_pil(self, client, tmp_path):
        img = Image.new("RGB", (64, 48), (120, 160, 200))
        path = tmp_path / "p.jpg"
        img.save(path)
        for photo in (path, np.asarray(img), img, io.BytesIO(path.read_bytes())):
            r = client.estimate(photo, outputs=["global"])
            assert r.image.width == 64 and r.pixels is None and r.panoramas is None and r.sky_dome is None

    def test_model_card_and_health(self, client):
        card = client.model_card()
        assert isinstance(card, ModelCardResponse) and card.model.preset == "tiny" and card.parameters > 0
        assert client.health().status == "ok"


class TestRender:
    def test_move_the_sun(self, client, est):
        edit = client.render(est, sun=(60, 25))
        assert isinstance(edit, RenderResponse) and isinstance(edit, RenderResult)
        assert edit.sun.azimuth_deg == pytest.approx(60) and edit.sun.elevation_deg == pytest.approx(25)
        assert edit.sky_dome.shape == (32, 128, 3) and len(edit.panoramas) == 2
        assert edit.panoramas[0].shape == (64, 128, 3) and np.isfinite(edit.panoramas[0]).all()
        assert edit.sun_light is not None

    def test_no_sun_and_datetime(self, client, est):
        assert client.render(est, sun=None, outputs=["sky_dome"]).sun is None
        r = client.render(est, datetime="2024-06-21T12:00:00+02:00", latitude=48.85, longitude=2.35,
                          heading_deg=180.0, outputs=["sky_dome"])
        assert r.sun.source == "datetime" and r.sun.elevation_deg > 50

    def test_request_from_codes(self, est):
        c = codes_from(est)
        assert len(c["local_codes"]) == 2 and c["pixels"] == [(10, 20), (399.5, 299.5)]
        req = render_request(est.model_dump(mode="json", by_alias=True), sun=(-90, 10))
        assert req.sun.azimuth_deg == -90 and len(req.local_codes) == 2 and req.sun_visible is None
        # the estimate's points keep their sun weights: lit 1, shadowed 0, uncertain its sun_visibility (SPEC 2.3)
        want = [1.0 if p.visibility_class == "lit" else 0.0 if p.visibility_class == "shadowed" else p.sun_visibility
                for p in est.pixels]
        assert req.sun_weight == pytest.approx(want)
        assert render_request(est).sun is not None or est.sun is None  # default: the estimate's own sun
        # a fraction of the sun per code replaces the estimate's lit / shadowed verdicts
        w = render_request(est, sun_weight=[0.5, 1.0])
        assert w.sun_weight == [0.5, 1.0] and w.sun_visible is None

    def test_sun_irradiance_passes_through(self, est):
        """The estimate's sun irradiance (null for head-less weights) goes along unless the call sets its own."""
        d = est.model_dump(mode="json", by_alias=True)
        assert codes_from(d)["sun_irradiance"] == d["global"]["sun_irradiance"]
        d["global"]["sun_irradiance"] = 12.5
        assert codes_from(d)["sun_irradiance"] == 12.5
        assert render_request(d).sun_irradiance == 12.5
        assert render_request(d, sun_irradiance=3.0).sun_irradiance == 3.0
        assert render_request(d, sun_irradiance=None).sun_irradiance is None
        assert "sun_irradiance" not in render_request(d, sun_irradiance=None).model_dump(exclude_unset=True)
        with pytest.raises(ValidationError, match="sun_irradiance"):
            render_request(d, sun_irradiance=-1.0)

    def test_render_of_an_estimate_reproduces_its_panoramas(self, client, est):
        r = client.render(est, outputs=["panoramas"])
        assert len(r.panoramas) == len(est.panoramas) == 2
        for a, b in zip(r.panoramas, est.panoramas):
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-3 * float(np.abs(b).max()))

    def test_bad_codes_are_refused_before_sending(self, client):
        with pytest.raises(ValidationError):
            client.render(sky_code=[0.0] * 15, sun_code=[0.0] * 45, sun=None)


class TestAsync:
    def test_async_estimate_and_render(self, server_url, photo):
        async def go():
            async with AsyncClient(server_url, timeout=120) as ac:
                e = await ac.estimate(photo, [(5, 5)])
                r = await ac.render(e, sun=(0, 45), outputs=["sky_dome", "panoramas"])
                card = await ac.model_card()
                return e, r, card

        e, r, card = asyncio.run(go())
        assert isinstance(e, EstimateResult) and e.panoramas[0].shape == (64, 128, 3)
        assert isinstance(r, RenderResult) and r.panoramas[0].shape == (64, 128, 3) and r.sun.azimuth_deg == 0
        assert card.model.preset == "tiny"


class TestErrors:
    def test_4xx_names_the_problem(self, client, photo):
        with pytest.raises(APIError) as e:
            client.estimate(photo, pixels=[(400, 10)])
        assert e.value.status == 422 and e.value.kind == "invalid_input" and "pixels[0]" in e.value.detail
        with pytest.raises(APIError) as e:
            client.estimate(b"not an image")
        assert e.value.status == 422 and "image" in str(e.value)
        with pytest.raises(APIError) as e:
            client.estimate(photo, quality="nope")
        assert e.value.status == 422 and "quality" in e.value.detail

    def test_413_too_large(self, client):
        with pytest.raises(APIError) as e:
            client.estimate(b"\xff\xd8\xff" + bytes(3_100_000))
        assert e.value.status == 413 and e.value.kind == "body_too_large"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Flaky(httpx.HTTPTransport):
    """Refuses the first ``fails`` connections, then behaves."""

    def __init__(self, fails: int):
        super().__init__()
        self.fails, self.calls = fails, 0

    def handle_request(self, request):
        self.calls += 1
        if self.calls <= self.fails:
            raise httpx.ConnectError("connection refused (test)", request=request)
        return super().handle_request(request)


class TestRetries:
    def test_connection_errors_are_retried(self, server_url):
        t = _Flaky(fails=2)
        with Client(server_url, retries=2, backoff_s=0.01, transport=t) as c:
            assert c.health().status == "ok"
        assert t.calls == 3

    def test_gives_up_with_a_clear_error(self):
        port = _free_port()
        with Client(f"http://127.0.0.1:{port}", retries=1, backoff_s=0.01) as c, pytest.raises(ConnectionFailed) as e:
            c.model_card()
        assert e.value.attempts == 2 and f"127.0.0.1:{port}" in str(e.value)

    def test_503_is_retried_after_retry_after(self):
        calls = []

        def handler(request):
            calls.append(request.url.path)
            if len(calls) == 1:
                return httpx.Response(503, headers={"Retry-After": "0"},
                                      json={"error": "overloaded", "detail": "server busy"})
            return httpx.Response(200, json={"status": "ok", "models": ["standard"],
                                             "inference": {"running": 0, "waiting": 0, "capacity": 9,
                                                           "cached_images": 0}})

        with Client("http://svc", retries=2, transport=httpx.MockTransport(handler)) as c:
            assert c.health().status == "ok"
        assert calls == ["/healthz", "/healthz"]
        with Client("http://svc", retries=0, transport=httpx.MockTransport(handler)) as c:
            calls.clear()
            with pytest.raises(APIError) as e:
                c.health()
        assert e.value.status == 503 and e.value.kind == "overloaded" and e.value.retry_after == 0

    def test_read_timeout_is_not_retried(self):
        calls = []

        def handler(request):
            calls.append(1)
            raise httpx.ReadTimeout("slow", request=request)

        transport = httpx.MockTransport(handler)
        with Client("http://svc", timeout=5, retries=3, transport=transport) as c, pytest.raises(RequestTimeout, match="5"):
            c.model_card()
        assert len(calls) == 1
