"""POST /v1/estimate: the response contract, encodings, caching, and every bad-input case (never a 500)."""

from __future__ import annotations

import base64
import io
import json

import numpy as np
import OpenEXR
import pytest
import torch
from PIL import Image

from model.lighting.sh import SH_TO_THREEJS, project_sh


class TestEstimateContract:
    def test_smoke(self, full, h):
        assert set(full) == {"model", "image", "global", "sun_light", "pixels", "visibility", "timing_ms"}
        assert set(full["model"]) >= {"name", "preset", "version", "sha256"}
        assert full["model"]["preset"] == "tiny" and full["model"]["quality"] == "balanced"
        assert len(full["model"]["sha256"]) == 64
        h.assert_all_finite(full)

    def test_image_and_fit_echo(self, full, image):
        im = full["image"]
        assert (im["width"], im["height"]) == (400, 300)
        assert im["sha256"] == __import__("hashlib").sha256(image).hexdigest()
        fit = im["fit"]
        assert fit["method"] == "resize" and (fit["net_width"], fit["net_height"]) == (320, 240)
        assert fit["scale_x"] == pytest.approx(0.8) and fit["scale_y"] == pytest.approx(0.8)

    def test_global(self, full):
        g = full["global"]
        assert len(g["sky_code"]) == 16 and len(g["sun_code"]) == 45
        assert 0.0 <= g["no_sun_probability"] <= 1.0
        if g["sun"] is not None:
            s = g["sun"]
            assert -180.0 < s["azimuth_deg"] <= 180.0 and -90.0 <= s["elevation_deg"] <= 90.0
            assert np.linalg.norm(s["direction"]) == pytest.approx(1.0, abs=1e-5)
            assert 1 <= len(s["top_k"]) and set(s["top_k"][0]) == {"azimuth_deg", "elevation_deg", "probability"}
            probs = [c["probability"] for c in s["top_k"]]
            assert probs == sorted(probs, reverse=True)
            light = full["sun_light"]
            assert light["direction"] == pytest.approx(s["direction"])
            assert len(light["irradiance_rgb"]) == 3 and min(light["irradiance_rgb"]) >= 0
            x, y, z = light["direction"]
            assert light["direction_threejs"] == pytest.approx([x, z, -y])
        else:
            assert full["sun_light"] is None

    def test_pixels(self, full):
        px = full["pixels"]
        assert [(p["x"], p["y"]) for p in px] == [(10, 20), (399.5, 299.5), (-0.5, -0.5), (200, 150)]
        for p in px:
            assert 0.0 <= p["sun_visibility"] <= 1.0
            assert p["visibility_class"] in ("lit", "shadowed", "uncertain")
            assert len(p["local_code"]) == 64
            assert len(p["sh"]["coefficients"]) == 9 and all(len(r) == 3 for r in p["sh"]["coefficients"])
            assert len(p["sh"]["threejs"]) == 27
        assert all(p["in_view"] for p in px)
        # SPEC §2.4 mapping: x_net = (x + 0.5) * 0.8 - 0.5
        assert px[0]["x_net"] == pytest.approx(10.5 * 0.8 - 0.5) and px[0]["y_net"] == pytest.approx(20.5 * 0.8 - 0.5)
        assert px[1]["x_net"] == pytest.approx(319.5) and px[2]["y_net"] == pytest.approx(-0.5)

    def test_exr_round_trip(self, full, h, tmp_path):
        dome, hdr = h.read_exr(full["global"]["sky_dome_exr"], tmp_path)
        assert dome.shape == (32, 128, 3) and dome.dtype == np.float32
        assert hdr["compression"] == OpenEXR.ZIP_COMPRESSION
        assert np.isfinite(dome).all() and dome.min() >= 0
        for p in full["pixels"]:
            pano, hdr = h.read_exr(p["panorama_exr"], tmp_path)
            assert pano.shape == (64, 128, 3) and pano.dtype == np.float32 and np.isfinite(pano).all()

    def test_sh_matches_panorama(self, full, h, tmp_path):
        p = full["pixels"][0]
        pano, _ = h.read_exr(p["panorama_exr"], tmp_path)
        L = project_sh(torch.from_numpy(pano).permute(2, 0, 1).double())
        ours = torch.tensor(p["sh"]["coefficients"], dtype=torch.float64)
        torch.testing.assert_close(ours, L, rtol=1e-4, atol=1e-4)
        three = torch.tensor(p["sh"]["threejs"], dtype=torch.float64).reshape(9, 3)
        torch.testing.assert_close(three, SH_TO_THREEJS @ ours, rtol=1e-6, atol=1e-6)

    def test_previews_and_visibility(self, full):
        def png(s):
            return Image.open(io.BytesIO(base64.b64decode(s)))

        assert png(full["global"]["sky_dome_png"]).size == (128, 32)
        pv = full["pixels"][0]["previews"]
        assert png(pv["panorama_png"]).size == (128, 64)
        sphere = png(pv["sphere_png"])
        assert sphere.mode == "RGBA" and sphere.size == (64, 64)
        vis = full["visibility"]
        m = png(vis["png"])
        assert (vis["width"], vis["height"]) == (320, 240) == m.size and m.mode == "L"

    def test_timing(self, full):
        t = full["timing_ms"]
        assert {"encode", "global", "local", "render", "total"} <= set(t)
        assert all(v >= 0 for v in t.values())


class TestEstimateOptions:
    def test_defaults_have_no_blobs(self, post, h):
        r = post(pixels="[[5, 5]]")
        assert r.status_code == 200
        j = h.strict_json(r)
        assert j["global"]["sky_dome_exr"] is None and j["pixels"][0]["panorama_exr"] is None
        assert j["pixels"][0]["sh"] is None and j["visibility"] is None
        assert "render" not in j["timing_ms"]  # no panorama was asked for

    def test_feature_cache(self, post, h):
        img = h.png_bytes(seed=11)
        first = h.strict_json(post(img, pixels="[[1, 1]]"))
        second = h.strict_json(post(img, pixels="[[1, 1], [2, 2]]"))
        assert first["image"]["feature_cache"] == "miss" and second["image"]["feature_cache"] == "hit"
        assert "encode" not in second["timing_ms"]  # the backbone did not run again
        assert second["global"]["sky_code"] == first["global"]["sky_code"]
        assert second["pixels"][0]["local_code"] == pytest.approx(first["pixels"][0]["local_code"], abs=1e-5)

    def test_global_only_skips_local_branch(self, post, h):
        j = h.strict_json(post(h.png_bytes(seed=12), pixels="[[1, 1]]", outputs="global"))
        assert j["pixels"] is None and "local" not in j["timing_ms"]
        assert j["global"] is not None

    def test_local_only(self, post, h):
        j = h.strict_json(post(pixels="[[1, 1]]", outputs="local"))
        assert j["global"] is None and j["sun_light"] is None and len(j["pixels"]) == 1

    def test_outputs_as_json_list(self, post):
        assert post(outputs='["global", "sky_dome"]').status_code == 200

    @pytest.mark.parametrize("fit", ["crop", "pad"])
    def test_fit_methods(self, post, h, fit):
        img = h.png_bytes(640, 240, seed=3)  # 8:3
        j = h.strict_json(post(img, pixels="[[0, 0], [639, 239]]", fit=fit))
        f = j["image"]["fit"]
        assert f["method"] == fit
        seen = [p["in_view"] for p in j["pixels"]]
        if fit == "crop":
            assert f["offset_x"] == 0 + (640 - 320) // 2 and f["scale_x"] == pytest.approx(1.0)
            assert seen == [False, False]  # outside the centre 320x240 crop: clamped to its border
            assert j["pixels"][0]["x_net"] == pytest.approx(-0.5)
        else:
            assert f["offset_y"] == -((480 - 240) // 2) and f["scale_y"] == pytest.approx(0.5)
            assert seen == [True, True]

    def test_half_encoding(self, post, h, tmp_path):
        j = h.strict_json(post(pixels="[[3, 3]]", outputs="sky_dome,panoramas", encoding="exr-half"))
        dome, _ = h.read_exr(j["global"]["sky_dome_exr"], tmp_path)
        assert dome.dtype == np.float16 and np.isfinite(dome).all() and dome.max() <= 65504

    def test_quality_modes(self, post, client, h):
        j = h.strict_json(post(quality="fast"))  # the settings' extra "fast" (a random tiny) replaces the built-in
        assert j["model"]["quality"] == "fast" and j["model"]["sha256"] is None
        card = client.get("/v1/model").json()
        assert card["qualities"] == ["fast", "balanced", "best"]
        modes = {m["name"]: m for m in card["modes"]}
        assert modes["balanced"]["default"] and modes["best"]["visibility"] == "map" and modes["fast"]["description"]
        assert modes["balanced"]["source"] == modes["best"]["source"] == "weights"

    @pytest.mark.parametrize("q", ["balanced", "best"])
    def test_builtin_modes_share_the_weights(self, post, client, h, q):
        j = h.strict_json(post(quality=q, pixels="[[10, 20], [200, 150]]", outputs="global,local,sh,panoramas"))
        assert j["model"]["quality"] == q
        assert j["model"]["sha256"] == client.get("/v1/model").json()["model"]["sha256"]
        assert j["model"]["local_decoder"] == "renderer" and j["model"]["precision"] in ("fp32", "bf16")
        assert j["model"]["visibility"] == ("map" if q == "best" else "pixels")
        assert len(j["pixels"]) == 2 and j["pixels"][0]["sh"] and j["pixels"][0]["panorama_exr"]
        engine = client.app.state.engine
        other_q = "best" if q == "balanced" else "balanced"
        ours, other = engine.models[q], engine.models[other_q]
        assert ours is not other and ours.mode.name == q and other.mode.name == other_q
        pa, pb = dict(ours.named_parameters()), dict(other.named_parameters())
        assert pa.keys() == pb.keys() and all(pa[k].data_ptr() == pb[k].data_ptr() for k in pa)  # one copy

    def test_former_mode_alias_is_refused(self, post):
        r = post(quality="standard")
        assert r.status_code == 422 and "standard" in r.text and "balanced" in r.text

    def test_balanced_matches_best(self, post, h):
        kw = dict(pixels="[[10, 20], [200, 150], [399, 299]]", outputs="global,local")
        a, b = h.strict_json(post(quality="balanced", **kw)), h.strict_json(post(quality="best", **kw))
        assert a["global"]["sky_code"] == b["global"]["sky_code"]
        for pa, pb in zip(a["pixels"], b["pixels"]):
            assert abs(pa["sun_visibility"] - pb["sun_visibility"]) < 0.02 and pa["local_code"] == pb["local_code"]

    def test_jpeg_and_webp(self, post, h):
        for fmt in ("JPEG", "WEBP"):
            assert post(h.png_bytes(160, 200, seed=4, fmt=fmt)).status_code == 200


class TestEstimateBinary:
    def test_single_pixel_returns_exr(self, post, h, tmp_path):
        r = post(pixels="[[7, 8]]", headers={"Accept": "image/x-exr"})
        assert r.status_code == 200 and r.headers["content-type"] == "image/x-exr"
        pano, hdr = h.read_exr(r.content, tmp_path)
        assert pano.shape == (64, 128, 3) and pano.dtype == np.float32 and hdr["compression"] == OpenEXR.ZIP_COMPRESSION
        j = h.strict_json(post(pixels="[[7, 8]]", outputs="panoramas"))
        same, _ = h.read_exr(j["pixels"][0]["panorama_exr"], tmp_path)
        np.testing.assert_array_equal(pano, same)

    def test_no_pixel_returns_dome(self, post, h, tmp_path):
        r = post(headers={"Accept": "image/x-exr"})
        assert r.status_code == 200 and r.headers["x-urbanlight-panorama"] == "sky_dome"
        assert h.read_exr(r.content, tmp_path)[0].shape == (32, 128, 3)

    def test_json_preferred(self, post):
        r = post(headers={"Accept": "application/json, image/x-exr;q=0.5"})
        assert r.headers["content-type"].startswith("application/json")

    def test_several_pixels_406(self, post):
        r = post(pixels="[[1, 1], [2, 2]]", headers={"Accept": "image/x-exr"})
        assert r.status_code == 406 and "one panorama" in r.json()["detail"]


class TestEstimateErrors:
    @pytest.mark.parametrize("pixels, needle", [
        ("[[400, 10]]", "pixels[0] = [400, 10]: outside"),
        ("[[1, 1], [10, -0.6]]", "pixels[1]"),
        ("[[1, 300]]", "outside the 400x300 image"),
        ("[[NaN, 1]]", "finite"),
        ("[[1, Infinity]]", "finite"),
        ("[[1, -Infinity]]", "finite"),
        ("[[1, 2, 3]]", "pair of numbers"),
        ('[["1", 2]]', "pair of numbers"),
        ("[[true, 2]]", "pair of numbers"),
        ("[1, 2]", "pair of numbers"),
        ('{"x": 1}', "JSON list"),
        ("[[1, 2]", "not valid JSON"),
        (json.dumps([[1, 1]] * 17), "17 points exceed the limit of 16"),
    ])
    def test_bad_pixels(self, post, pixels, needle):
        r = post(pixels=pixels)
        assert r.status_code == 422, r.text
        assert r.json()["error"] == "invalid_input" and needle in r.json()["detail"]

    def test_bad_image(self, post, h):
        good = h.png_bytes(seed=5)
        cases = {b"": "empty", b"hello, not an image": "not a recognised image", good[: len(good) // 2]: "truncated"}
        for data, needle in cases.items():
            r = post(data)
            assert r.status_code == 422, r.text
            assert needle in r.json()["detail"]

    def test_decompression_bomb(self, post):
        buf = io.BytesIO()
        Image.new("RGB", (2100, 2000), (10, 20, 30)).save(buf, format="PNG")  # 4.2 MP > 4 MP, ~13 kB
        r = post(buf.getvalue())
        assert r.status_code == 422 and "exceeds the limit" in r.json()["detail"]

    def test_body_too_large(self, post):
        r = post(b"\0" * 3_100_000)
        assert r.status_code == 413 and r.json()["error"] == "body_too_large"

    def test_body_too_large_streamed(self, client):
        def chunks():
            for _ in range(40):
                yield b"x" * 100_000

        r = client.post("/v1/estimate", content=chunks(),
                        headers={"content-type": "multipart/form-data; boundary=zzz"})
        assert r.status_code == 413

    @pytest.mark.parametrize("form, needle", [
        ({"outputs": "global,bogus"}, "bogus"),
        ({"fit": "squash"}, "fit"),
        ({"encoding": "png"}, "encoding"),
        ({"quality": "ultra"}, "ultra"),
        ({"top_k": "0"}, "top_k"),
    ])
    def test_bad_options(self, post, form, needle):
        r = post(**form)
        assert r.status_code == 422 and needle in r.json()["detail"]

    def test_missing_image(self, client):
        r = client.post("/v1/estimate", data={"pixels": "[]"})
        assert r.status_code == 422 and "image" in r.json()["detail"]

    def test_not_multipart(self, client):
        r = client.post("/v1/estimate", json={"image": "x"})
        assert r.status_code == 422
