"""What the server answers to odd requests (issue 27): short escaped excerpts, no Python type names, duplicate
fields and empty ``outputs`` refused, ``outputs`` as a list or a string on both endpoints, a cap on the answer's
size, and static names that cannot raise. The app of tests/service (16 pixels, 3,000,000-byte bodies).
"""

from __future__ import annotations

import json
import re

import pytest
from fastapi.testclient import TestClient

from service.main import create_app
from service.outputs import response_bytes
from service.routers.demo import SHIPPED
from tests.client.helpers import random_settings
from tests.reliability.conftest import RENDER_BODY, assert_clean_200, assert_json_error, encode, photo

EVERY = "global,local,visibility,sh,previews,sky_dome,panoramas"
PYTHON_NAMES = re.compile(r"<class |UploadFile|\bstr\b|\bint\b|\bfloat\b|\bbool\b|NoneType|\bdict\b|instance of")


def img() -> bytes:
    return encode(photo(40, 30))


# ------------------------------------------------------------------------------------------------ excerpts
@pytest.mark.parametrize("field", ["quality", "outputs", "fit", "encoding"])
def test_a_huge_refused_value_is_quoted_short(post, field):
    value = "é\u0000<script>" + "q" * 1_000_000
    r = post(img(), **{field: value})
    j = assert_json_error(r, 422)
    assert len(r.content) < 2000, len(r.content)
    assert "\u0000" not in j["detail"] and field in j["detail"]
    assert "q" * 100 not in r.text


def test_excerpt_is_escaped(post):
    r = post(img(), quality="bad\u0000\u202ename")
    detail = assert_json_error(r, 422, "quality")["detail"]
    assert "\u0000" not in detail and "\u202e" not in detail and "\\u0000" in detail and "\\u202e" in detail


@pytest.mark.parametrize("case", ["image-as-text", "render-wrong-types", "render-sun-string", "top-k-text"])
def test_messages_name_no_python_type(client, post, render, case):
    if case == "image-as-text":
        r = client.post("/v1/estimate", data={"image": "not a file"})
    elif case == "render-wrong-types":
        r = render(sun={"azimuth_deg": "12", "elevation_deg": True}, sun_visible=[0])
    elif case == "render-sun-string":
        r = render(sun="north")
    else:
        r = post(img(), top_k="many")
    j = assert_json_error(r, 422)
    text = json.dumps([j["detail"], [e["msg"] for e in j.get("errors") or []]])
    assert not PYTHON_NAMES.search(text), text


def test_an_unknown_field_name_is_quoted_short(render):
    r = render(**{"k" * 100_000: 1})
    assert_json_error(r, 422, "Extra inputs are not permitted")
    assert len(r.content) < 1000


# ------------------------------------------------------------------------------------------------ fields
@pytest.mark.parametrize("field", ["image", "pixels", "quality", "fit", "encoding", "top_k"])
def test_a_single_valued_field_twice_is_a_422(client, field):
    values = {"pixels": ["[[1, 1]]", "[[2, 2]]"], "quality": ["fast", "best"], "fit": ["crop", "pad"],
              "encoding": ["exr", "exr-half"], "top_k": ["1", "2"]}
    files = [("image", ("a.png", img(), "image/png"))]
    if field == "image":
        files.append(("image", ("b.png", encode(photo(20, 10)), "image/png")))
    else:
        files += [(field, (None, v)) for v in values[field]]
    r = client.post("/v1/estimate", files=files)
    assert_json_error(r, 422, field, "2 times")


@pytest.mark.parametrize("outputs", [",,,", " , ", "[]", '["", " "]'])
def test_outputs_naming_nothing_is_a_422(post, render, outputs):
    assert_json_error(post(img(), outputs=outputs), 422, "outputs", "names no output")


@pytest.mark.parametrize("outputs", [",,,", [], ""])
def test_render_outputs_naming_nothing_is_a_422(render, outputs):
    assert_json_error(render(outputs=outputs), 422, "outputs", "names no output")


def test_estimate_outputs_as_string_list_or_repeated_field(client, post):
    def sections(r):
        j = assert_clean_200(r)
        return {k for k in ("global", "pixels", "visibility") if j.get(k) is not None}

    assert sections(post(img(), outputs="global,visibility")) == {"global", "visibility"}
    assert sections(post(img(), outputs='["global", "visibility"]')) == {"global", "visibility"}
    r = client.post("/v1/estimate", files=[("image", ("a.png", img(), "image/png")), ("outputs", (None, "global")),
                                           ("outputs", (None, "visibility"))])
    assert sections(r) == {"global", "visibility"}
    assert sections(post(img())) == {"global", "pixels"}  # the default, global,local


def test_render_outputs_as_list_or_string(render):
    a = assert_clean_200(render(outputs=["sky_dome", "sh"]))
    b = assert_clean_200(render(outputs="sky_dome, sh"))
    assert a["sky_dome_exr"] and b["sky_dome_exr"] and a["sky_dome_exr"] == b["sky_dome_exr"]
    assert b["sun_light"] is None and b["panoramas_exr"] is None
    assert_json_error(render(outputs="sky_dome,everything"), 422, "outputs")


# ------------------------------------------------------------------------------------------------ answer size
@pytest.fixture(scope="module")
def capped():
    """The test limits with a 1 MB cap on answers."""
    with TestClient(create_app(random_settings(max_response_bytes=1_000_000))) as c:
        yield c


def test_many_pixels_times_every_output_is_refused_naming_the_cap(capped):
    pts = json.dumps([[i, i % 30] for i in range(16)])
    r = capped.post("/v1/estimate", files={"image": ("a.png", img(), "image/png")},
                    data={"pixels": pts, "outputs": EVERY})
    j = assert_json_error(r, 422, "max_response_bytes", "1000000")
    most = int(re.search(r"at most (\d+)", j["detail"]).group(1))
    assert 0 < most < 16
    ok = capped.post("/v1/estimate", files={"image": ("a.png", img(), "image/png")},
                     data={"pixels": json.dumps([[i, i % 30] for i in range(most)]), "outputs": EVERY})
    assert ok.status_code == 200 and len(ok.content) <= 1_000_000
    # without panoramas and previews the same pixels fit
    assert capped.post("/v1/estimate", files={"image": ("a.png", img(), "image/png")},
                       data={"pixels": pts, "outputs": "global,local,sh"}).status_code == 200


def test_render_answer_is_capped(capped):
    body = {**RENDER_BODY, "local_codes": [[0.0] * 64] * 16, "outputs": ["panoramas", "previews"]}
    assert_json_error(capped.post("/v1/render", json=body), 422, "max_response_bytes")
    body["encoding"] = "exr-half"
    body["outputs"] = ["sh"]
    assert capped.post("/v1/render", json=body).status_code == 200


@pytest.mark.parametrize("encoding", ["exr", "exr-half"])
def test_the_size_bound_holds(post, encoding):
    """The estimate is an upper bound of the real answer (with every output, as many pixels as allowed)."""
    import numpy as np
    from PIL import Image

    noisy = encode(Image.fromarray(np.random.default_rng(3).integers(0, 255, (48, 64, 3), dtype=np.uint8)))
    r = post(noisy, pixels=json.dumps([[i * 4, i * 3] for i in range(16)]), outputs=EVERY, encoding=encoding)
    assert r.status_code == 200
    bound = response_bytes(16, set(EVERY.split(",")), encoding == "exr-half")
    assert len(r.content) <= bound and len(r.content) > bound / 8, (len(r.content), bound)


# ------------------------------------------------------------------------------------------------ static files
@pytest.mark.parametrize("name", ["a" * 250 + ".js", "a" * 255 + ".js", "b" * 5000, "x%00.js", "app.js%00",
                                  "..%2f..%2fmain.py", "%2e%2e/%2e%2e/settings.py", "", "%2e", "app.js%2f",
                                  "app.js/", "APP.JS", "index.html%2f..%2fapp.js", "//etc/passwd", "\u00e9.css"])
def test_no_static_name_raises(client, name):
    r = client.get("/static/" + name)
    assert r.status_code == 404 and r.json()["error"] == "not_found", (name[:40], r.status_code)
    assert len(r.content) < 400


def test_shipped_static_files_are_served(client):
    assert {"app.js", "index.html", "style.css"} <= set(SHIPPED)
    for name in SHIPPED:
        r = client.get("/static/" + name)
        assert r.status_code == 200 and r.content == SHIPPED[name].read_bytes()
