"""GET /healthz, GET /v1/model, OpenAPI docs, unknown routes, overload (503 + Retry-After)."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from service.main import create_app
from service.settings import Settings


class TestHealth:
    def test_healthz(self, client):
        r = client.get("/healthz")
        assert r.status_code == 200
        j = r.json()
        assert j["status"] == "ok" and j["models"] == ["fast", "balanced", "best"]
        assert j["inference"]["capacity"] == 1 + 4

    def test_model_card(self, client, checkpoint, h):
        r = client.get("/v1/model")
        assert r.status_code == 200
        j = h.strict_json(r)
        assert j["model"]["name"] == "urbanlight-tiny-test" and j["model"]["preset"] == "tiny"
        assert j["model"]["sha256"] == __import__("hashlib").sha256(checkpoint.read_bytes()).hexdigest()
        assert j["parameters"] > 0 and j["limits"]["max_pixels_per_request"] == 16
        assert j["card"]["config"]

    def test_docs(self, client):
        assert client.get("/docs").status_code == 200
        spec = client.get("/openapi.json").json()
        assert {"/v1/estimate", "/v1/render", "/v1/model", "/healthz"} <= set(spec["paths"])

    def test_unknown_route_and_method(self, client):
        r = client.get("/v1/nothing")
        assert r.status_code == 404 and r.json()["error"] == "not_found"
        assert client.get("/v1/estimate").status_code == 405


@pytest.fixture(scope="module")
def busy(checkpoint):
    s = Settings(weights=checkpoint, max_concurrency=1, queue_size=0, retry_after_s=7, cache_size=0)
    with TestClient(create_app(s)) as c:
        yield c


class TestOverload:
    def test_503_with_retry_after_and_healthz_answers(self, busy, h):
        gate = busy.app.state.gate
        body = {"sky_code": [0.0] * 16, "sun_code": [0.0] * 45, "sun": None}
        held = gate.slot()
        busy.portal.call(held.__aenter__)  # the only slot is taken, no queue (on the app's event loop)
        try:
            r = busy.post("/v1/render", json=body)
            assert r.status_code == 503 and r.headers["retry-after"] == "7"
            assert r.json()["error"] == "overloaded"
            r = busy.post("/v1/estimate", files={"image": ("a.png", h.png_bytes(64, 48), "image/png")})
            assert r.status_code == 503
            hz = busy.get("/healthz")
            assert hz.status_code == 200 and hz.json()["inference"]["running"] == 1
        finally:
            busy.portal.call(held.__aexit__, None, None, None)
        assert busy.post("/v1/render", json=body).status_code == 200


class TestStartup:
    def test_bad_checkpoint_fails_startup(self, tmp_path):
        bad = tmp_path / "bad.pt"
        bad.write_bytes(b"not a checkpoint")
        from model.errors import CheckpointError

        with pytest.raises(CheckpointError, match="bad.pt"), TestClient(create_app(Settings(weights=bad))):
            pass

    def test_random_weights(self):
        with TestClient(create_app(Settings(random_weights=True, preset="tiny"))) as c:
            j = c.get("/v1/model").json()
            assert j["model"]["random_weights"] is True and j["model"]["sha256"] is None
