"""model.imaging.decode_fitted (issue 27): an upload decoded straight to the 320x240 grid at a cost bounded by the
output; extreme aspect ratios refused from the header; the mapping that of fit_image on the full upload."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image, ImageFile

from model.errors import InputError
from model.imaging import decode_fitted, decode_image, fit_image
from tests.reliability.test_hostile import png_header_only

METHODS = ("resize", "crop", "pad")


def enc(im: Image.Image, fmt: str = "PNG", **kw) -> bytes:
    buf = io.BytesIO()
    im.save(buf, format=fmt, **kw)
    return buf.getvalue()


def gradient(w: int, h: int) -> Image.Image:
    y, x = np.mgrid[0:h, 0:w]
    a = np.stack([x * 255 // max(1, w - 1), y * 255 // max(1, h - 1), (x + y) * 255 // max(1, w + h - 2)], -1)
    return Image.fromarray(a.astype(np.uint8))


def mapping(f) -> tuple:
    return f.width, f.height, f.method, f.scale_x, f.scale_y, f.offset_x, f.offset_y


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("size", [(1, 1), (64, 48), (400, 300), (1200, 200), (300, 900)])
def test_small_uploads_are_exactly_fit_image(size, method):
    """Too small to reduce (under 2x the grid per axis of the fitted region): bit-identical to the old path."""
    data = enc(gradient(*size))
    a, b = decode_fitted(data, method), fit_image(decode_image(data), method)
    assert mapping(a) == mapping(b)
    assert np.array_equal(a.image.numpy(), b.image.numpy())


def exif_jpeg(im: Image.Image, orientation: int) -> bytes:
    exif = Image.Exif()
    exif[0x0112] = orientation
    return enc(im, "JPEG", quality=95, exif=exif.tobytes())


LARGE = {
    "jpeg": lambda im: enc(im, "JPEG", quality=95),
    "jpeg-exif-6": lambda im: exif_jpeg(im, 6),
    "jpeg-exif-3": lambda im: exif_jpeg(im, 3),
    "jpeg-exif-7": lambda im: exif_jpeg(im, 7),
    "png-rgba": lambda im: enc(im.convert("RGBA")),
    "png-palette": lambda im: enc(im.convert("P", palette=Image.Palette.ADAPTIVE)),
    "png-16bit": lambda im: enc(Image.fromarray(np.asarray(im.convert("L")).astype(np.uint16) * 257)),
    "cmyk-jpeg": lambda im: enc(im.convert("CMYK"), "JPEG", quality=95),
    "webp": lambda im: enc(im, "WEBP", quality=95),
}


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("kind", LARGE)
def test_large_uploads_match_the_full_size_fit(kind, method):
    """2,600 x 1,300 (reduced by 4 or more per axis): same mapping; pixels within a few grey levels of the fit of
    the full-size decode (box reduction before the final resample; a letterbox edge may move by one pixel)."""
    data = LARGE[kind](gradient(2600, 1300))
    a, b = decode_fitted(data, method), fit_image(decode_image(data), method)
    assert mapping(a) == mapping(b)
    d = (a.image - b.image).abs()
    assert float(d.mean()) < 0.004 and float(np.percentile(d.numpy(), 99)) < 0.04, (float(d.mean()), float(d.max()))


@pytest.mark.parametrize("w, h", [(40_000_000, 1), (1, 40_000_000), (10_000_000, 4), (3300, 100)])
def test_extreme_aspect_refused_before_decoding(monkeypatch, w, h):
    """The header decides: no pixel is decoded (ImageFile.load would raise here)."""
    def no_decoding(self):
        raise AssertionError("decoded")

    monkeypatch.setattr(ImageFile.ImageFile, "load", no_decoding)
    with pytest.raises(InputError, match=rf"{w}x{h} has an aspect ratio of .* beyond the limit of 32:1"):
        decode_fitted(png_header_only(w, h), "resize", max_pixels=40_000_000)


def test_aspect_at_the_limit_is_decoded():
    f = decode_fitted(enc(gradient(3200, 100)), "pad")
    assert (f.width, f.height) == (3200, 100) and f.image.shape == (3, 240, 320)


def test_limits_are_settings():
    data = enc(gradient(400, 10))
    with pytest.raises(InputError, match="limit of 8:1"):
        decode_fitted(data, "resize", max_aspect=8)
    assert decode_fitted(data, "resize", max_aspect=None).width == 400
    with pytest.raises(InputError, match="exceeds the limit of 3999"):
        decode_fitted(data, "resize", max_pixels=3999)
    with pytest.raises(InputError, match="fit: unknown method"):
        decode_fitted(data, "stretch")


def test_a_big_jpeg_is_decoded_at_reduced_scale(monkeypatch):
    """A 4,000 x 3,000 JPEG asks the decoder for 1/4 scale (DCT scaling): it is never held at full size."""
    from PIL import JpegImagePlugin

    real = JpegImagePlugin.JpegImageFile.draft
    sizes = []

    def spy(self, mode, size):
        out = real(self, mode, size)
        sizes.append(self.size)
        return out

    monkeypatch.setattr(JpegImagePlugin.JpegImageFile, "draft", spy)
    f = decode_fitted(enc(gradient(4000, 3000), "JPEG"), "resize")
    assert (f.width, f.height) == (4000, 3000) and f.image.shape == (3, 240, 320)
    assert sizes == [(1000, 750)], sizes
