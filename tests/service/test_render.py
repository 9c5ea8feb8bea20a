"""POST /v1/render: stateless edits (sun moves, sky swaps, sun from date and place) and their errors."""

from __future__ import annotations

import math

import numpy as np
import pytest

from model.facade import DEFAULT_WEIGHTS


@pytest.fixture(scope="session")
def codes(full) -> dict:
    return {"sky_code": full["global"]["sky_code"], "sun_code": full["global"]["sun_code"],
            "local": full["pixels"][0]["local_code"]}


def body(codes, **kw) -> dict:
    b = {"sky_code": codes["sky_code"], "sun_code": codes["sun_code"], "sun": {"azimuth_deg": 30, "elevation_deg": 40}}
    b.update(kw)
    return b


class TestRender:
    def test_smoke(self, client, codes, h, tmp_path):
        r = client.post("/v1/render", json=body(codes, local_codes=[codes["local"]] * 2,
                                                outputs=["sky_dome", "panoramas", "sh", "previews", "sun_light"]))
        assert r.status_code == 200, r.text
        j = h.strict_json(r)
        h.assert_all_finite(j)
        assert j["sun"]["source"] == "request" and j["sun"]["above_horizon"]
        assert h.read_exr(j["sky_dome_exr"], tmp_path)[0].shape == (32, 128, 3)
        assert len(j["panoramas_exr"]) == 2 and len(j["sh"]) == 2 and len(j["previews"]) == 2
        assert h.read_exr(j["panoramas_exr"][0], tmp_path)[0].shape == (64, 128, 3)
        assert j["sun_light"]["direction"] == pytest.approx(j["sun"]["direction"])
        d = np.array(j["sun"]["direction"])
        el, az = math.radians(40), math.radians(30)
        np.testing.assert_allclose(d, [math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)],
                                   atol=1e-6)

    def test_reproduces_estimate_dome(self, client, full, codes, h, tmp_path):
        s = full["global"]["sun"]
        sun = None if s is None else {"azimuth_deg": s["azimuth_deg"], "elevation_deg": s["elevation_deg"]}
        j = h.strict_json(client.post("/v1/render", json=body(codes, sun=sun)))
        ours = h.read_exr(j["sky_dome_exr"], tmp_path)[0]
        theirs = h.read_exr(full["global"]["sky_dome_exr"], tmp_path)[0]
        np.testing.assert_allclose(ours, theirs, rtol=1e-4, atol=1e-4)

    def test_azimuth_wraps(self, client, codes, h, tmp_path):
        a = h.strict_json(client.post("/v1/render", json=body(codes, sun={"azimuth_deg": 30, "elevation_deg": 40})))
        b = h.strict_json(client.post("/v1/render", json=body(codes, sun={"azimuth_deg": 390 - 720,
                                                                           "elevation_deg": 40})))
        assert b["sun"]["azimuth_deg"] == pytest.approx(30)
        np.testing.assert_array_equal(h.read_exr(a["sky_dome_exr"], tmp_path)[0], h.read_exr(b["sky_dome_exr"], tmp_path)[0])
        c = h.strict_json(client.post("/v1/render", json=body(codes, sun={"azimuth_deg": -180, "elevation_deg": 10})))
        assert c["sun"]["azimuth_deg"] == 180.0

    def test_moving_the_sun_changes_the_dome(self, client, codes, h, tmp_path):
        a = h.strict_json(client.post("/v1/render", json=body(codes, sun={"azimuth_deg": -90, "elevation_deg": 20})))
        b = h.strict_json(client.post("/v1/render", json=body(codes, sun={"azimuth_deg": 90, "elevation_deg": 20})))
        assert not np.array_equal(h.read_exr(a["sky_dome_exr"], tmp_path)[0], h.read_exr(b["sky_dome_exr"], tmp_path)[0])

    def test_no_sun(self, client, codes, h):
        for sun in (None, {"azimuth_deg": 10, "elevation_deg": -5}):
            j = h.strict_json(client.post("/v1/render", json=body(codes, sun=sun, local_codes=[codes["local"]])))
            assert j["sun_light"] is None
            assert (j["sun"] is None) == (sun is None)
            if sun is not None:
                assert j["sun"]["above_horizon"] is False

    def test_sun_visible_false_drops_the_sun(self, client, codes, h, tmp_path):
        j = h.strict_json(client.post("/v1/render", json=body(
            codes, sun={"azimuth_deg": 0, "elevation_deg": 45}, local_codes=[codes["local"]] * 2,
            sun_visible=[True, False])))
        lit, shadowed = (h.read_exr(p, tmp_path)[0] for p in j["panoramas_exr"])
        assert lit.sum() >= shadowed.sum()

    def test_sun_weight_keeps_that_fraction_of_the_sun(self, client, codes, h, tmp_path):
        sun = {"azimuth_deg": 0, "elevation_deg": 45}
        j = h.strict_json(client.post("/v1/render", json=body(codes, sun=sun, local_codes=[codes["local"]] * 3,
                                                              sun_weight=[1.0, 0.25, 0.0])))
        full, quarter, none = (h.read_exr(p, tmp_path)[0] for p in j["panoramas_exr"])
        assert full.sum() > none.sum()
        np.testing.assert_allclose(quarter, none + 0.25 * (full - none), rtol=1e-3, atol=1e-3 * float(full.max()))
        k = h.strict_json(client.post("/v1/render", json=body(codes, sun=sun, local_codes=[codes["local"]] * 2,
                                                              sun_visible=[True, False])))
        lit, shadowed = (h.read_exr(p, tmp_path)[0] for p in k["panoramas_exr"])
        np.testing.assert_allclose(lit, full, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(shadowed, none, rtol=1e-5, atol=1e-5)

    def test_sun_irradiance_sets_the_suns_brightness_wherever_it_is(self, client, full, codes, h):
        """The session weights have no irradiance head (estimate: null); a given irradiance is what the sun carries
        at any position (sun_light integrates P_sun - P_sky over the patch, so it lies within the sky's share)."""
        assert full["global"]["sun_irradiance"] is None
        got = []
        for az, el in ((-90, 10), (30, 40), (150, 80)):
            j = h.strict_json(client.post("/v1/render", json=body(codes, sun={"azimuth_deg": az, "elevation_deg": el},
                                                                  sun_irradiance=2000.0, outputs=["sun_light"])))
            got.append(float(np.mean(j["sun_light"]["irradiance_rgb"])))
        assert all(1900.0 < e <= 2000.0 + 1e-2 for e in got), got
        j = h.strict_json(client.post("/v1/render", json=body(codes, sun_irradiance=0.0, outputs=["sun_light"])))
        assert max(j["sun_light"]["irradiance_rgb"]) == 0.0

    def test_datetime(self, client, codes, h):
        # London, midsummer noon UTC: the sun is due south at ~62 deg; a camera facing south (heading 180) sees it ahead
        when = {"datetime": "2024-06-21T12:00:00Z", "latitude": 51.48, "longitude": 0.0, "heading_deg": 180.0}
        b = body(codes, **when)
        del b["sun"]
        j = h.strict_json(client.post("/v1/render", json=b))
        s = j["sun"]
        assert s["source"] == "datetime" and s["above_horizon"]
        assert s["elevation_deg"] == pytest.approx(62.0, abs=0.5)
        assert abs(s["azimuth_deg"]) < 2.0
        # heading east (90): the southern sun is to the camera's right
        b["heading_deg"] = 90.0
        assert h.strict_json(client.post("/v1/render", json=b))["sun"]["azimuth_deg"] == pytest.approx(89.0, abs=2.0)

    def test_binary(self, client, codes, h, tmp_path):
        r = client.post("/v1/render", json=body(codes, local_codes=[codes["local"]]), headers={"Accept": "image/x-exr"})
        assert r.status_code == 200 and r.headers["x-urbanlight-panorama"] == "local"
        assert h.read_exr(r.content, tmp_path)[0].shape == (64, 128, 3)
        r = client.post("/v1/render", json=body(codes), headers={"Accept": "image/x-exr"})
        assert h.read_exr(r.content, tmp_path)[0].shape == (32, 128, 3)
        r = client.post("/v1/render", json=body(codes, local_codes=[codes["local"]] * 2),
                        headers={"Accept": "image/x-exr"})
        assert r.status_code == 406


class TestRenderErrors:
    @pytest.mark.parametrize("change, needle", [
        ({"sky_code": [0.0] * 15}, "sky_code"),
        ({"sun_code": [0.0] * 46}, "sun_code"),
        ({"sun": {"azimuth_deg": 0, "elevation_deg": 91}}, "elevation_deg"),
        ({"sun": {"azimuth_deg": 0, "elevation_deg": -90.5}}, "elevation_deg"),
        ({"sun": {"azimuth_deg": 0}}, "elevation_deg"),
        ({"sun": {"azimuth_deg": 0, "elevation_deg": 10, "x": 1}}, "x"),
        ({"local_codes": [[0.0] * 63]}, "local_codes"),
        ({"local_codes": [[0.0] * 64] * 17}, "17 codes exceed the limit of 16"),
        ({"local_codes": [[0.0] * 64], "sun_visible": [True, False]}, "sun_visible"),
        ({"outputs": ["everything"]}, "outputs"),
        ({"quality": "ultra"}, "ultra"),
        ({"datetime": "2024-06-21T12:00:00Z"}, "not both"),
        ({"latitude": 10.0}, "only used with 'datetime'"),
        ({"unknown_field": 1}, "unknown_field"),
        # values of another JSON type that pydantic's lax mode would coerce (the schema fuzzer found true -> 1.0)
        ({"sun": {"azimuth_deg": 0, "elevation_deg": True}}, "expected a number, got a boolean"),
        ({"sun": {"azimuth_deg": "12", "elevation_deg": 10}}, "expected a number, got a string"),
        ({"sky_code": [False] + [0.0] * 15}, "sky_code.0"),
        ({"local_codes": [[0.0] * 64], "sun_visible": [0]}, "expected true or false, got a number"),
        ({"local_codes": [[0.0] * 64], "sun_visible": ["yes"]}, "sun_visible.0"),
        ({"local_codes": [[0.0] * 64], "sun_weight": [1.5]}, "sun_weight.0"),
        ({"local_codes": [[0.0] * 64], "sun_weight": [True]}, "expected a number, got a boolean"),
        ({"local_codes": [[0.0] * 64], "sun_weight": [0.5, 0.5]}, "sun_weight: 2 values for 1 local codes"),
        ({"local_codes": [[0.0] * 64], "sun_weight": [0.5], "sun_visible": [True]}, "give one of them"),
        ({"sun": None, "datetime": 1718971200, "latitude": 0.0, "longitude": 0.0}, "expected an ISO 8601"),
        ({"sun_irradiance": -1.0}, "sun_irradiance"),
        ({"sun_irradiance": 1e7}, "sun_irradiance"),
        ({"sun_irradiance": True}, "expected a number, got a boolean"),
        ({"sun_irradiance": "3"}, "expected a number, got a string"),
    ])
    def test_bad_body(self, client, codes, change, needle):
        r = client.post("/v1/render", json=body(codes, **change))
        assert r.status_code == 422, r.text
        assert needle in r.json()["detail"]

    @pytest.mark.parametrize("bad", ["NaN", "Infinity", "-Infinity"])
    def test_non_finite_codes(self, client, codes, bad):
        text = (f'{{"sky_code": [{bad}' + ", 0" * 15 + '], "sun_code": [' + ", ".join(["0"] * 45) + '], "sun": null}')
        r = client.post("/v1/render", content=text, headers={"content-type": "application/json"})
        assert r.status_code == 422 and "sky_code.0" in r.json()["detail"] and "finite" in r.json()["detail"]
        text = text.replace('"sun": null', f'"sun": {{"azimuth_deg": {bad}, "elevation_deg": 0}}').replace(bad, "0", 1)
        r = client.post("/v1/render", content=text, headers={"content-type": "application/json"})
        assert r.status_code == 422 and "azimuth_deg" in r.json()["detail"]

    def test_sun_or_datetime_required(self, client, codes):
        b = body(codes)
        del b["sun"]
        r = client.post("/v1/render", json=b)
        assert r.status_code == 422 and "sun: required" in r.json()["detail"]

    def test_datetime_needs_place_and_timezone(self, client, codes):
        b = body(codes, datetime="2024-06-21T12:00:00Z", latitude=51.0, longitude=0.0)
        del b["sun"]
        r = client.post("/v1/render", json=b)
        assert r.status_code == 422 and "heading_deg" in r.json()["detail"]
        b.update(datetime="2024-06-21T12:00:00", heading_deg=0.0)
        r = client.post("/v1/render", json=b)
        assert r.status_code == 422 and "timezone" in r.json()["detail"]
        b.update(datetime="2024-06-21T12:00:00Z", latitude=91.0)
        assert client.post("/v1/render", json=b).status_code == 422

    def test_not_json(self, client):
        r = client.post("/v1/render", content=b"{not json", headers={"content-type": "application/json"})
        assert r.status_code == 422


def _sunny_street() -> bytes:
    """A drawn sunny street (PNG): blue sky, a lit facade beside its shadowed side, a hard shadow on the pavement."""
    import io

    from PIL import Image

    a = np.zeros((240, 320, 3), np.float32)
    y = np.linspace(0, 1, 90)[:, None, None]
    a[:90] = np.array([0.35, 0.55, 0.95]) * (1 - 0.4 * y) + 0.4 * y
    a[90:] = [0.85, 0.8, 0.7]
    a[20:200, :110] = [0.9, 0.75, 0.6]
    a[20:200, 110:150] = [0.25, 0.22, 0.22]
    for r in range(120, 240):
        a[r, 150:min(320, int(150 + (r - 120) * 1.2))] = [0.2, 0.2, 0.24]
    a += np.random.default_rng(0).normal(0, 0.02, a.shape)
    buf = io.BytesIO()
    Image.fromarray((np.clip(a, 0, 1) * 255).astype(np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


@pytest.fixture(scope="module")
def shipped():
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings

    with TestClient(create_app(Settings(weights=DEFAULT_WEIGHTS))) as c:
        yield c


@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason="shipped weights not present yet")
class TestRenderShippedWeights:
    """Issue 5: with real weights, edits do what they say."""

    def test_moving_the_sun_moves_the_brightest_pixel(self, shipped, h, tmp_path):
        j = h.strict_json(shipped.post("/v1/estimate", files={"image": ("a.png", h.png_bytes(), "image/png")}))
        g = j["global"]
        for az, el in ((-120.0, 30.0), (45.0, 60.0), (150.0, 15.0)):
            r = h.strict_json(shipped.post("/v1/render", json={"sky_code": g["sky_code"], "sun_code": g["sun_code"],
                                                               "sun": {"azimuth_deg": az, "elevation_deg": el}}))
            dome = h.read_exr(r["sky_dome_exr"], tmp_path)[0].sum(-1)
            row, col = np.unravel_index(dome.argmax(), dome.shape)
            el_px = 90 - (row + 0.5) * 180 / 64
            az_px = (col + 0.5) * 360 / 128 - 180
            d_px = np.array([math.cos(math.radians(el_px)) * math.sin(math.radians(az_px)),
                             math.cos(math.radians(el_px)) * math.cos(math.radians(az_px)), math.sin(math.radians(el_px))])
            assert np.dot(d_px, r["sun"]["direction"]) > math.cos(math.radians(12))

    def test_swapping_the_sky_code(self, shipped, h, tmp_path):
        def photo(sky, ground):
            a = np.zeros((240, 320, 3), np.uint8)
            a[:100], a[100:] = sky, ground
            buf = __import__("io").BytesIO()
            __import__("PIL.Image", fromlist=["Image"]).fromarray(a).save(buf, format="PNG")
            return buf.getvalue()

        a, b = (h.strict_json(shipped.post("/v1/estimate", files={"image": ("a.png", img, "image/png")},
                                           data={"outputs": "sky_dome"}))["global"]
                for img in (photo((90, 150, 240), (120, 110, 100)), photo((200, 200, 205), (90, 90, 90))))
        sun = a["sun"] and {"azimuth_deg": a["sun"]["azimuth_deg"], "elevation_deg": a["sun"]["elevation_deg"]}
        r = h.strict_json(shipped.post("/v1/render", json={"sky_code": b["sky_code"], "sun_code": a["sun_code"],
                                                           "sun": sun}))
        swapped = h.read_exr(r["sky_dome_exr"], tmp_path)[0]
        dome_a, dome_b = (h.read_exr(g["sky_dome_exr"], tmp_path)[0] for g in (a, b))

        def dist(x, y):
            return np.abs(np.log1p(x) - np.log1p(y)).mean()

        assert dist(swapped, dome_b) < dist(dome_a, dome_b)

    def test_the_estimates_sun_irradiance_round_trips(self, shipped, h, tmp_path):
        """The shipped weights have the irradiance head: /v1/estimate reports it, /v1/render given it and the
        estimate's sun reproduces the estimate's dome, and a moved sun keeps that brightness."""
        j = h.strict_json(shipped.post("/v1/estimate", files={"image": ("a.png", _sunny_street(), "image/png")},
                                       data={"outputs": "global,sky_dome"}))
        found = j["global"]
        assert found["sun"] is not None, "the sunny street photo should have a sun"
        E = found["sun_irradiance"]
        assert E is not None and 0 < E < 1e4
        sun = {"azimuth_deg": found["sun"]["azimuth_deg"], "elevation_deg": found["sun"]["elevation_deg"]}
        req = {"sky_code": found["sky_code"], "sun_code": found["sun_code"], "sun_irradiance": E}
        r = h.strict_json(shipped.post("/v1/render", json={**req, "sun": sun}))
        np.testing.assert_allclose(h.read_exr(r["sky_dome_exr"], tmp_path)[0],
                                   h.read_exr(found["sky_dome_exr"], tmp_path)[0], rtol=1e-4, atol=1e-4)
        lights = []
        for el in (10.0, 45.0, 80.0):
            r = h.strict_json(shipped.post("/v1/render", json={**req, "sun": {"azimuth_deg": 0.0, "elevation_deg": el},
                                                               "outputs": ["sun_light"]}))
            lights.append(float(np.mean(r["sun_light"]["irradiance_rgb"])))
        assert max(lights) <= E * 1.001 and min(lights) > 0.8 * E, (lights, E)
