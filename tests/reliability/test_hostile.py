"""Hostile input through the HTTP API (issue 7): every case is a 4xx JSON error that names the problem, or a 200
where the input is legitimately valid, and never a 5xx or a non-finite number.

The app is the one of tests/service (limits: 16 pixels per request, 3,000,000-byte bodies, 4,000,000-pixel images).
Decisions tested here and documented in the API: a sun azimuth is any finite number and wraps to
(−180°, 180°] (540° → 180°); an elevation outside [−90°, 90°] is a 422; codes of any finite float32 magnitude
decode to finite panoramas (they are clamped to ±1e6, ``model.facade.CODE_LIMIT``).
"""

from __future__ import annotations

import copy
import json
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from tests.reliability.conftest import RENDER_BODY, assert_clean_200, assert_json_error, encode, photo

W, H = 64, 48
"""Size of the small test pictures."""
MAX_PIXELS = 16
"""max_pixels_per_request of the test app."""


# ------------------------------------------------------------------------------------------------ test images
def png_header_only(w: int, h: int) -> bytes:
    """A PNG that declares w x h RGB pixels but holds one empty scanline: a decompression bomb's header, 70 bytes."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0")) + chunk(b"IEND", b"")


def sixteen_bit_png() -> bytes:
    a = (np.linspace(0, 65535, W)[None, :] * np.ones((H, 1))).astype(np.uint16)
    return encode(Image.fromarray(a))


def palette_with_transparency() -> bytes:
    im = photo(W, H).convert("P", palette=Image.Palette.ADAPTIVE, colors=16)
    return encode(im, "PNG", transparency=0)


def exif_rotated(orientation: int = 6) -> bytes:
    """A W x H JPEG whose EXIF orientation says: rotate (6 = 90° clockwise, so it shows as H x W)."""
    exif = Image.Exif()
    exif[0x0112] = orientation
    return encode(photo(W, H), "JPEG", exif=exif.tobytes())


VALID_IMAGES = {  # id: (bytes builder, reported (width, height))
    "1x1": (lambda: encode(photo(1, 1)), (1, 1)),
    "cmyk-jpeg": (lambda: encode(photo(W, H, "CMYK"), "JPEG"), (W, H)),
    "16-bit-png": (sixteen_bit_png, (W, H)),
    "rgba-png": (lambda: encode(photo(W, H, "RGBA")), (W, H)),
    "la-png": (lambda: encode(photo(W, H, "LA")), (W, H)),
    "palette-png": (lambda: encode(photo(W, H, "P")), (W, H)),
    "palette-transparency-png": (palette_with_transparency, (W, H)),
    "greyscale-png": (lambda: encode(photo(W, H, "L")), (W, H)),
    "bilevel-png": (lambda: encode(photo(W, H, "1")), (W, H)),
    "greyscale-jpeg": (lambda: encode(photo(W, H, "L"), "JPEG"), (W, H)),
    "webp-alpha": (lambda: encode(photo(W, H, "RGBA"), "WEBP"), (W, H)),
    "exif-orientation-6": (exif_rotated, (H, W)),
    "exif-orientation-8": (lambda: exif_rotated(8), (H, W)),
    "extreme-aspect-pad": (lambda: encode(photo(3200, 100)), (3200, 100)),  # at the 32:1 limit
    "extreme-aspect-tall": (lambda: encode(photo(50, 1600)), (50, 1600)),
}

BAD_IMAGES = {  # id: (bytes builder, status, words of the detail)
    "empty-file": (lambda: b"", 422, ["image", "empty"]),
    "text": (lambda: b"hello, this is not an image", 422, ["image", "not a recognised image format"]),
    "zeros": (lambda: bytes(5000), 422, ["image", "not a recognised"]),
    "truncated-jpeg": (lambda: encode(photo(200, 150), "JPEG")[:600], 422, ["image", "truncated"]),
    "truncated-png": (lambda: encode(photo(200, 150))[:300], 422, ["image", "truncated"]),
    "header-only-jpeg": (lambda: b"\xff\xd8\xff\xe0\x00\x10JFIF\x00", 422, ["image"]),
    "bomb-20000x20000-png": (lambda: png_header_only(20000, 20000), 422, ["image", "4000000"]),
    "bomb-4001x1000-png": (lambda: png_header_only(4001, 1000), 422, ["image", "exceeds the limit of 4000000"]),
    "svg": (lambda: b'<svg xmlns="http://www.w3.org/2000/svg" width="10" height="10"/>', 422, ["image"]),
    "aspect-30000x1-png": (lambda: encode(photo(30000, 1)), 422, ["image", "30000x1", "aspect ratio", "32:1"]),
    "aspect-1x3301-header": (lambda: png_header_only(1, 3301), 422, ["image", "aspect ratio", "limit of 32:1"]),
    "eps-not-decoded": (lambda: b"%!PS-Adobe-3.0 EPSF-3.0\n%%BoundingBox: 0 0 10 10\n", 422, ["image"]),
}


@pytest.mark.parametrize("name", VALID_IMAGES)
def test_odd_but_valid_images(post, name):
    """Unusual modes, formats and sizes decode; EXIF rotation is applied before the size is reported."""
    build, (w, h) = VALID_IMAGES[name]
    fit = "pad" if name.startswith("extreme-aspect") else "resize"
    r = post(build(), pixels=json.dumps([[0, 0], [w - 0.5, h - 0.5]]), fit=fit)
    j = assert_clean_200(r)
    assert (j["image"]["width"], j["image"]["height"]) == (w, h)
    assert len(j["pixels"]) == 2


def test_exif_rotation_moves_the_valid_pixel_range(post):
    """After orientation 6 the upload is H x W: (H-1, W-1) is inside, (W-1, H-1) outside and named."""
    data = exif_rotated(6)
    assert_clean_200(post(data, pixels=json.dumps([[H - 1, W - 1]])))
    assert_json_error(post(data, pixels=json.dumps([[W - 1, H - 1]])), 422, f"outside the {H}x{W} image")


@pytest.mark.parametrize("name", BAD_IMAGES)
def test_bad_images(post, name):
    build, status, needles = BAD_IMAGES[name]
    assert_json_error(post(build()), status, *needles)


# ------------------------------------------------------------------------------------------------ estimate form
ESTIMATE_FORMS = {  # id: (form fields, status, words of the detail)
    "pixels-nan": ({"pixels": "[[NaN, 1]]"}, 422, ["pixels[0]", "finite"]),
    "pixels-inf": ({"pixels": "[[1, Infinity]]"}, 422, ["pixels[0]", "finite"]),
    "pixels-minus-inf": ({"pixels": "[[-Infinity, 1]]"}, 422, ["pixels[0]", "finite"]),
    "pixels-overflow-float": ({"pixels": "[[1e400, 1]]"}, 422, ["pixels[0]", "finite"]),
    "pixels-negative": ({"pixels": "[[-1, 5]]"}, 422, ["pixels[0]", "outside", "-0.5"]),
    "pixels-just-outside": ({"pixels": "[[399.51, 5]]"}, 422, ["pixels[0]", "outside the 400x300 image"]),
    "pixels-huge": ({"pixels": "[[1e300, 1e300]]"}, 422, ["pixels[0]", "outside"]),
    "pixels-400-digit-int": ({"pixels": f"[[1{'0' * 400}, 1]]"}, 422, ["pixels[0]", "finite"]),
    "pixels-5000-digit-int": ({"pixels": f"[[1{'0' * 5000}, 1]]"}, 422, ["pixels", "digits"]),
    "pixels-deep-nesting": ({"pixels": "[" * 100_000 + "]" * 100_000}, 422, ["pixels", "json"]),
    "pixels-not-json": ({"pixels": "four, five"}, 422, ["pixels", "not valid JSON"]),
    "pixels-object": ({"pixels": '{"x": 1, "y": 2}'}, 422, ["pixels", "list"]),
    "pixels-strings": ({"pixels": '[["1", "2"]]'}, 422, ["pixels[0]", "pair of numbers"]),
    "pixels-bools": ({"pixels": "[[true, false]]"}, 422, ["pixels[0]", "pair of numbers"]),
    "pixels-triple": ({"pixels": "[[1, 2, 3]]"}, 422, ["pixels[0]", "pair of numbers"]),
    "pixels-thousands": ({"pixels": json.dumps([[1, 1]] * 5000)}, 422, ["5000 points", f"limit of {MAX_PIXELS}"]),
    "pixels-one-over-limit": ({"pixels": json.dumps([[1, 1]] * (MAX_PIXELS + 1))}, 422, [f"limit of {MAX_PIXELS}"]),
    "pixels-four-corners": ({"pixels": "[[-0.5, -0.5], [399.5, -0.5], [-0.5, 299.5], [399.5, 299.5]]",
                             "outputs": "global,local,sh,panoramas"}, 200, []),
    "pixels-at-limit": ({"pixels": json.dumps([[5, 5]] * MAX_PIXELS)}, 200, []),
    "outputs-unknown": ({"outputs": "global,everything"}, 422, ["outputs", "everything"]),
    "outputs-json-bad": ({"outputs": f"[1{'0' * 5000}]"}, 422, ["outputs"]),
    "quality-unknown": ({"quality": "ultra"}, 422, ["quality", "ultra", "balanced"]),
    "fit-unknown": ({"fit": "stretch"}, 422, ["fit"]),
    "encoding-unknown": ({"encoding": "png"}, 422, ["encoding"]),
    "top-k-zero": ({"top_k": "0"}, 422, ["top_k"]),
    "top-k-huge": ({"top_k": "1" + "0" * 30}, 422, ["top_k"]),
    "top-k-nan": ({"top_k": "nan"}, 422, ["top_k"]),
    "path-in-quality": ({"quality": "/etc/passwd"}, 422, ["quality"]),
}


@pytest.mark.parametrize("name", ESTIMATE_FORMS)
def test_estimate_form(post, name):
    form, status, needles = ESTIMATE_FORMS[name]
    r = post(**form)
    if status == 200:
        assert_clean_200(r)
    else:
        assert_json_error(r, status, *needles)


def test_exr_for_several_pixels_is_406(post):
    r = post(pixels="[[1, 1], [2, 2]]", headers={"Accept": "image/x-exr"})
    assert_json_error(r, 406, "one panorama", "2 pixels")


# ------------------------------------------------------------------------------------------------ render body
RENDER_CASES = {  # id: (changes to RENDER_BODY, ``...`` = drop the key; status; words of the detail)
    "sky-code-short": ({"sky_code": [0.0] * 15}, 422, ["sky_code", "16"]),
    "sun-code-long": ({"sun_code": [0.0] * 46}, 422, ["sun_code", "45"]),
    "local-code-short": ({"local_codes": [[0.0] * 63]}, 422, ["local_codes", "64"]),
    "codes-strings": ({"sky_code": ["a"] * 16}, 422, ["sky_code"]),
    "local-codes-over-limit": ({"local_codes": [[0.0] * 64] * (MAX_PIXELS + 1)}, 422, [f"limit of {MAX_PIXELS}"]),
    "sun-visible-mismatch": ({"local_codes": [[0.0] * 64], "sun_visible": [True, False]}, 422, ["sun_visible"]),
    "sun-elevation-95": ({"sun": {"azimuth_deg": 0, "elevation_deg": 95}}, 422, ["elevation_deg", "90"]),
    "sun-elevation-minus-91": ({"sun": {"azimuth_deg": 0, "elevation_deg": -91}}, 422, ["elevation_deg"]),
    "sun-missing-field": ({"sun": {"azimuth_deg": 0}}, 422, ["elevation_deg"]),
    "sun-extra-field": ({"sun": {"azimuth_deg": 0, "elevation_deg": 10, "x": 1}}, 422, ["x"]),
    "unknown-field": ({"sky_path": "/etc/passwd"}, 422, ["sky_path"]),
    "datetime-naive": ({"sun": ..., "datetime": "2024-06-21T12:00:00", "latitude": 48.0, "longitude": 2.0,
                        "heading_deg": 0}, 422, ["timezone"]),
    "datetime-no-place": ({"sun": ..., "datetime": "2024-06-21T12:00:00Z"}, 422, ["datetime"]),
    "latitude-91": ({"sun": ..., "datetime": "2024-06-21T12:00:00Z", "latitude": 91, "longitude": 0,
                     "heading_deg": 0}, 422, ["latitude"]),
    "outputs-unknown": ({"outputs": ["everything"]}, 422, ["outputs"]),
    "quality-unknown": ({"quality": "ultra"}, 422, ["quality", "ultra"]),
    "codes-huge-1e6": ({"sky_code": [1e6] * 16, "sun_code": [-1e6] * 45, "local_codes": [[1e6] * 64],
                        "sun": {"azimuth_deg": 10, "elevation_deg": 30}, "outputs": ["sh", "sun_light"]}, 200, []),
    "codes-near-float32-max": ({"sky_code": [3e38] * 16, "sun_code": [3e38] * 45, "local_codes": [[-3e38] * 64],
                                "sun": {"azimuth_deg": 0, "elevation_deg": 45}, "outputs": ["sh", "sun_light"]},
                               200, []),
    "codes-beyond-float32": ({"sky_code": [1e300] * 16}, 422, ["sky_code", "float32"]),
    "sun-at-horizon": ({"sun": {"azimuth_deg": 180, "elevation_deg": 0}, "local_codes": [[0.0] * 64]}, 200, []),
    "sun-at-zenith": ({"sun": {"azimuth_deg": -180, "elevation_deg": 90}, "local_codes": [[0.0] * 64]}, 200, []),
    "sun-azimuth-huge": ({"sun": {"azimuth_deg": 1e300, "elevation_deg": 10}}, 200, []),
    "heading-huge": ({"sun": ..., "datetime": "2024-06-21T12:00:00Z", "latitude": 48.0, "longitude": 2.0,
                      "heading_deg": -1e300}, 200, []),
}


@pytest.mark.parametrize("name", RENDER_CASES)
def test_render_body(render, name):
    changes, status, needles = RENDER_CASES[name]
    r = render(**changes)
    if status == 200:
        j = assert_clean_200(r)
        if "sh" in changes.get("outputs", []):
            assert all(abs(v) < 1e30 for s in j["sh"] for row in s["coefficients"] for v in row)
    else:
        assert_json_error(r, status, *needles)


@pytest.mark.parametrize("azimuth, wrapped", [(540.0, 180.0), (-540.0, 180.0), (-180.0, 180.0), (190.0, -170.0),
                                              (720.0, 0.0), (-90.0, -90.0)])
def test_render_azimuth_wraps(render, azimuth, wrapped):
    """Decision (documented in the schema): any finite azimuth is accepted and wrapped to (-180, 180]."""
    j = assert_clean_200(render(sun={"azimuth_deg": azimuth, "elevation_deg": 20}))
    assert j["sun"]["azimuth_deg"] == pytest.approx(wrapped, abs=1e-9)


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
@pytest.mark.parametrize("field", ["sky_code", "sun_code", "local_codes"])
def test_render_non_finite_codes(client, field, literal):
    """A NaN/∞ literal anywhere in a code (Python's JSON parser reads them) is a 422 naming the field."""
    body = copy.deepcopy({**RENDER_BODY, "local_codes": [[0.0] * 64]})
    value = body[field]
    (value[0] if field == "local_codes" else value)[3] = "@"
    text = json.dumps(body).replace('"@"', literal)
    r = client.post("/v1/render", content=text, headers={"content-type": "application/json"})
    assert_json_error(r, 422, field)


# ------------------------------------------------------------------------------------------------ raw requests
RAW_CASES = {  # id: (method, path, content, headers, status, words of the detail)
    "estimate-empty-body": ("POST", "/v1/estimate", b"", {}, 422, ["image"]),
    "estimate-json-body": ("POST", "/v1/estimate", b'{"image": "x"}', {"content-type": "application/json"}, 422,
                           ["image"]),
    "estimate-text-body": ("POST", "/v1/estimate", b"hello", {"content-type": "text/plain"}, 422, ["image"]),
    "estimate-broken-multipart": ("POST", "/v1/estimate", b"--xx\r\nContent-Disposition: form-data\r\n\r\n",
                                  {"content-type": "multipart/form-data; boundary=xx"}, (400, 422), []),
    "estimate-multipart-no-boundary": ("POST", "/v1/estimate", b"abc", {"content-type": "multipart/form-data"},
                                       (400, 422), []),
    "render-empty-body": ("POST", "/v1/render", b"", {"content-type": "application/json"}, 422, []),
    "render-not-json": ("POST", "/v1/render", b"{sky_code: 1", {"content-type": "application/json"}, 422, ["json"]),
    "render-text-plain": ("POST", "/v1/render", json.dumps(RENDER_BODY).encode(), {"content-type": "text/plain"},
                          422, []),
    "render-form": ("POST", "/v1/render", b"sky_code=1", {"content-type": "application/x-www-form-urlencoded"},
                    422, []),
    "render-deep-nesting": ("POST", "/v1/render", b"[" * 100_000, {"content-type": "application/json"}, (400, 422),
                            []),
    "render-5000-digit-int": ("POST", "/v1/render", b'{"sky_code": [1' + b"0" * 5000 + b"]}",
                              {"content-type": "application/json"}, (400, 422), []),
    "render-list-body": ("POST", "/v1/render", b"[1, 2]", {"content-type": "application/json"}, 422, []),
    "oversized-by-length": ("POST", "/v1/render", b"x" * 3_000_001, {"content-type": "application/json"}, 413,
                            ["3000000"]),
    "get-render": ("GET", "/v1/render", b"", {}, 405, []),
    "unknown-route": ("GET", "/v1/../../etc/passwd", b"", {}, 404, []),
    "static-traversal": ("GET", "/static/..%2f..%2fsettings.py", b"", {}, 404, ["no such file"]),
}


@pytest.mark.parametrize("name", RAW_CASES)
def test_raw_requests(client, name):
    method, path, content, headers, status, needles = RAW_CASES[name]
    r = client.request(method, path, content=content, headers=headers)
    assert_json_error(r, status, *needles)


def test_oversized_streamed_body_is_413(client):
    """A chunked upload without Content-Length is cut off once it passes the limit."""
    def chunks():
        for _ in range(40):
            yield b"\0" * 100_000

    r = client.post("/v1/render", content=chunks(), headers={"content-type": "application/json"})
    assert_json_error(r, 413, "3000000")
