"""Decoding uploads and fitting them to the 320x240 network grid (SPEC §2.4): decode_image, fit_image, FittedImage."""

from __future__ import annotations

import io
import math
import struct
import zlib

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from PIL import Image

from model.errors import InputError
from model.imaging import MAX_IMAGE_PIXELS, NET_H, NET_W, FittedImage, decode_image, fit_image

METHODS = ["resize", "crop", "pad"]


def _encode(im: Image.Image, fmt: str = "PNG", **kw) -> bytes:
    b = io.BytesIO()
    im.save(b, format=fmt, **kw)
    return b.getvalue()


def _png_header_only(w: int, h: int) -> bytes:
    """A PNG whose IHDR claims w x h (8-bit grey) with almost no pixel data: cheap decompression-bomb probe."""
    def chunk(t, d):
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    idat = chunk(b"IDAT", zlib.compress(b"\x00" * 16))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + idat + chunk(b"IEND", b"")


def _px(im: Image.Image, x: int, y: int) -> tuple:
    return tuple(int(v) for v in np.asarray(im)[y, x])


class TestDecodeImage:
    def test_smoke(self):
        im = decode_image(_encode(Image.new("RGB", (32, 24), (10, 200, 30))))
        assert im.mode == "RGB" and im.size == (32, 24) and _px(im, 5, 5) == (10, 200, 30)

    @pytest.mark.parametrize("size", [(1, 1), (2, 1), (1, 3), (320, 240), (1000, 3)])
    def test_cardinality(self, size):
        im = decode_image(_encode(Image.new("RGB", size, (1, 2, 3))))
        assert im.size == size and im.mode == "RGB"

    def test_rgb_jpeg(self):
        im = decode_image(_encode(Image.new("RGB", (16, 16), (200, 100, 50)), "JPEG", quality=95))
        assert im.mode == "RGB" and all(abs(a - b) <= 3 for a, b in zip(_px(im, 8, 8), (200, 100, 50)))

    def test_rgba_composited_on_white(self):
        src = Image.new("RGBA", (4, 4), (255, 0, 0, 255))
        src.putpixel((1, 1), (0, 0, 255, 0))  # fully transparent blue
        src.putpixel((2, 2), (0, 0, 0, 128))  # half-transparent black
        im = decode_image(_encode(src))
        assert im.mode == "RGB"
        assert _px(im, 0, 0) == (255, 0, 0) and _px(im, 1, 1) == (255, 255, 255)
        assert all(abs(v - 127) <= 1 for v in _px(im, 2, 2))

    def test_la(self):
        src = Image.new("LA", (4, 4), (90, 255))
        src.putpixel((3, 0), (0, 0))
        im = decode_image(_encode(src))
        assert im.mode == "RGB" and _px(im, 0, 0) == (90, 90, 90) and _px(im, 3, 0) == (255, 255, 255)

    def test_l(self):
        im = decode_image(_encode(Image.new("L", (5, 5), 77)))
        assert im.mode == "RGB" and _px(im, 2, 2) == (77, 77, 77)

    def test_bilevel(self):
        src = Image.new("1", (8, 8), 0)
        src.putpixel((4, 4), 1)
        im = decode_image(_encode(src))
        assert _px(im, 0, 0) == (0, 0, 0) and _px(im, 4, 4) == (255, 255, 255)

    def test_palette(self):
        src = Image.new("P", (4, 4), 1)
        src.putpalette([0, 0, 0, 10, 20, 30] + [0] * (256 * 3 - 6))
        im = decode_image(_encode(src))
        assert im.mode == "RGB" and _px(im, 0, 0) == (10, 20, 30)

    def test_palette_with_transparency(self):
        src = Image.new("P", (4, 4), 1)
        src.putpalette([0, 255, 0, 10, 20, 30] + [0] * (256 * 3 - 6))
        src.putpixel((0, 0), 0)
        im = decode_image(_encode(src, transparency=0))
        assert _px(im, 0, 0) == (255, 255, 255)  # the transparent index is white, not its palette green
        assert _px(im, 1, 1) == (10, 20, 30)

    def test_gif_with_transparency(self):
        src = Image.new("P", (4, 4), 1)
        src.putpalette([0, 255, 0, 10, 20, 30] + [0] * (256 * 3 - 6))
        src.putpixel((2, 2), 0)
        im = decode_image(_encode(src, "GIF", transparency=0))
        assert _px(im, 2, 2) == (255, 255, 255) and _px(im, 0, 0) == (10, 20, 30)

    def test_cmyk_jpeg(self):
        red = decode_image(_encode(Image.new("CMYK", (8, 8), (0, 255, 255, 0)), "JPEG", quality=95))
        white = decode_image(_encode(Image.new("CMYK", (8, 8), (0, 0, 0, 0)), "JPEG", quality=95))
        assert red.mode == white.mode == "RGB"
        r = _px(red, 4, 4)
        assert r[0] > 240 and r[1] < 15 and r[2] < 15
        assert min(_px(white, 4, 4)) > 240

    @pytest.mark.parametrize(("value", "want"), [(65535, 255), (32768, 128), (0, 0), (1000, 4), (200, 1), (255, 1)])
    def test_16bit_png(self, value, want):
        """16-bit grey PNGs scale by 65535: a dark 16-bit image must stay dark (not be read as 8-bit)."""
        src = Image.fromarray(np.full((6, 6), value, dtype=np.uint16))
        data = _encode(src)
        assert Image.open(io.BytesIO(data)).mode.startswith("I")
        im = decode_image(data)
        assert im.mode == "RGB" and _px(im, 3, 3) == (want,) * 3

    def test_16bit_png_gradient(self):
        a = np.linspace(0, 65535, 64 * 4).astype(np.uint16).reshape(4, 64)
        im = np.asarray(decode_image(_encode(Image.fromarray(a))))[..., 0].astype(int)
        want = np.round(a.astype(np.float64) / 65535 * 255).astype(int)
        assert np.abs(im - want).max() <= 1

    def test_16bit_rgb_png(self):
        a = np.zeros((4, 4, 3), dtype=np.uint16)
        a[..., 0] = 65535
        data = _encode(Image.fromarray((a >> 8).astype(np.uint8)))  # Pillow writes 8-bit RGB; decode is RGB
        assert _px(decode_image(data), 0, 0) == (255, 0, 0)

    def test_webp(self):
        pytest.importorskip("PIL.WebPImagePlugin")
        im = decode_image(_encode(Image.new("RGB", (16, 16), (0, 0, 255)), "WEBP", lossless=True))
        assert _px(im, 8, 8) == (0, 0, 255)

    def test_exif_orientation_6_rotates(self):
        """Orientation 6: stored rows are the visual right side; decoded = rotated 90 deg clockwise."""
        src = Image.new("RGB", (40, 20), (0, 0, 0))
        for x in range(4):
            for y in range(4):
                src.putpixel((x, y), (255, 0, 0))  # stored top-left corner
        exif = Image.Exif()
        exif[0x0112] = 6
        im = decode_image(_encode(src, "JPEG", quality=95, exif=exif.tobytes()))
        assert im.size == (20, 40)
        assert _px(im, 18, 1)[0] > 200  # now the top-right corner
        assert _px(im, 1, 1)[0] < 60 and _px(im, 1, 38)[0] < 60

    def test_exif_orientation_1_unchanged(self):
        exif = Image.Exif()
        exif[0x0112] = 1
        im = decode_image(_encode(Image.new("RGB", (40, 20)), "JPEG", exif=exif.tobytes()))
        assert im.size == (40, 20)

    def test_one_pixel(self):
        im = decode_image(_encode(Image.new("RGB", (1, 1), (9, 8, 7))))
        assert im.size == (1, 1) and _px(im, 0, 0) == (9, 8, 7)

    def test_exception_empty(self):
        with pytest.raises(InputError, match="empty"):
            decode_image(b"")

    @pytest.mark.parametrize("data", [b"hello world, not an image", b"\x00" * 100, b"%PDF-1.4\n%...",
                                      bytes(range(256)) * 4])
    def test_exception_not_an_image(self, data):
        with pytest.raises(InputError, match="image"):
            decode_image(data)

    @pytest.mark.parametrize("fmt", ["JPEG", "PNG"])
    def test_exception_truncated(self, fmt):
        rng = np.random.default_rng(0)
        data = _encode(Image.fromarray(rng.integers(0, 255, (200, 300, 3), dtype=np.uint8)), fmt)
        with pytest.raises(InputError, match="image"):
            decode_image(data[: len(data) // 2])

    def test_exception_oversized(self):
        """A header that claims more pixels than the limit is refused before decoding."""
        side = int(math.isqrt(MAX_IMAGE_PIXELS)) + 10
        with pytest.raises(InputError, match="pixels"):
            decode_image(_png_header_only(side, side))
        with pytest.raises(InputError, match="pixels"):
            decode_image(_png_header_only(20000, 20000))  # beyond Pillow's own bomb limit too

    def test_exception_oversized_custom_limit(self):
        data = _encode(Image.new("RGB", (100, 100)))
        with pytest.raises(InputError, match="10000"):
            decode_image(data, max_pixels=9999)
        assert decode_image(data, max_pixels=10000).size == (100, 100)

    def test_exception_is_value_error(self):
        with pytest.raises(ValueError):
            decode_image(b"nope")


class TestFitImage:
    def test_smoke(self):
        f = fit_image(Image.new("RGB", (640, 480), (255, 0, 0)))
        assert isinstance(f, FittedImage) and f.method == "resize"
        torch.testing.assert_close(f.image[:, 100, 100], torch.tensor([1.0, 0.0, 0.0]))

    @pytest.mark.parametrize("method", METHODS)
    @pytest.mark.parametrize("size", [(1, 1), (7, 3), (320, 240), (640, 480), (480, 640), (1000, 400), (50, 200)])
    def test_cardinality(self, method, size):
        f = fit_image(Image.new("RGB", size, (30, 60, 90)), method)
        assert f.image.shape == (3, NET_H, NET_W) and f.image.dtype == torch.float32
        assert float(f.image.min()) >= 0 and float(f.image.max()) <= 1
        assert (f.width, f.height, f.method) == (*size, method)

    @pytest.mark.parametrize("method", ["", "stretch", "RESIZE", None])
    def test_exception(self, method):
        with pytest.raises(InputError, match="method"):
            fit_image(Image.new("RGB", (8, 6)), method)

    @pytest.mark.parametrize("method", METHODS)
    def test_4_3_is_identity_mapping(self, method):
        f = fit_image(Image.new("RGB", (640, 480)), method)
        assert (f.scale_x, f.scale_y, f.offset_x, f.offset_y) == (0.5, 0.5, 0.0, 0.0)
        g = fit_image(Image.new("RGB", (320, 240)), method)
        xy = torch.tensor([[0.0, 0.0], [5.0, 7.0], [319.0, 239.0], [-0.5, -0.5]])
        torch.testing.assert_close(g.to_net(xy), xy)

    @settings(max_examples=25)
    @given(W=st.integers(1, 900), H=st.integers(1, 900))
    def test_convention_resize_corners(self, W, H):
        """Image corners (-0.5, -0.5) and (W - 0.5, H - 0.5) map to the net grid's corners; centres map to centres."""
        f = fit_image(Image.new("RGB", (W, H)), "resize")
        xy = torch.tensor([[-0.5, -0.5], [W - 0.5, H - 0.5], [(W - 1) / 2, (H - 1) / 2]])
        want = torch.tensor([[-0.5, -0.5], [NET_W - 0.5, NET_H - 0.5], [(NET_W - 1) / 2, (NET_H - 1) / 2]])
        torch.testing.assert_close(f.to_net(xy), want, atol=1e-3, rtol=0)

    @settings(max_examples=25)
    @given(W=st.integers(1, 900), H=st.integers(1, 900))
    def test_convention_crop_region_corners(self, W, H):
        """The centred 4:3 crop's corners map to the grid corners; points outside the crop clamp onto it."""
        f = fit_image(Image.new("RGB", (W, H)), "crop")
        cw, ch = NET_W / f.scale_x, NET_H / f.scale_y
        assert cw <= W + 1e-6 and ch <= H + 1e-6
        assert abs(cw / ch - 4 / 3) <= 1.0 / min(cw, ch) + 1e-9 or min(cw, ch) <= 2
        x0, y0 = f.offset_x, f.offset_y
        assert 0 <= x0 <= W - cw + 0.5 + 1e-9 and 0 <= y0 <= H - ch + 0.5 + 1e-9  # centred (floor)
        xy = torch.tensor([[x0 - 0.5, y0 - 0.5], [x0 + cw - 0.5, y0 + ch - 0.5]])
        torch.testing.assert_close(f.to_net(xy), torch.tensor([[-0.5, -0.5], [NET_W - 0.5, NET_H - 0.5]]),
                                   atol=1e-3, rtol=0)
        out = f.to_net(torch.tensor([[-0.5, -0.5], [W - 0.5, H - 0.5]]))
        torch.testing.assert_close(out, torch.tensor([[-0.5, -0.5], [NET_W - 0.5, NET_H - 0.5]]), atol=1e-3, rtol=0)

    @settings(max_examples=25)
    @given(W=st.integers(1, 900), H=st.integers(1, 900))
    def test_convention_pad_corners(self, W, H):
        """The whole image lies inside the grid, centred; the padded canvas' corners are the grid corners."""
        f = fit_image(Image.new("RGB", (W, H)), "pad")
        pw, ph = NET_W / f.scale_x, NET_H / f.scale_y
        assert pw >= W - 1e-6 and ph >= H - 1e-6 and f.offset_x <= 0 and f.offset_y <= 0
        canvas = torch.tensor([[f.offset_x - 0.5, f.offset_y - 0.5], [f.offset_x + pw - 0.5, f.offset_y + ph - 0.5]])
        torch.testing.assert_close(f.to_net(canvas), torch.tensor([[-0.5, -0.5], [NET_W - 0.5, NET_H - 0.5]]),
                                   atol=1e-3, rtol=0)
        c = f.to_net(torch.tensor([[-0.5, -0.5], [W - 0.5, H - 0.5]]))
        assert (c[0] >= -0.5 - 1e-4).all() and c[1, 0] <= NET_W - 0.5 + 1e-3 and c[1, 1] <= NET_H - 0.5 + 1e-3
        # centred to within one source pixel
        assert abs((c[0, 0] + c[1, 0]) / 2 - (NET_W - 1) / 2) <= f.scale_x / 2 + 1e-3
        assert abs((c[0, 1] + c[1, 1]) / 2 - (NET_H - 1) / 2) <= f.scale_y / 2 + 1e-3

    @pytest.mark.parametrize("method", METHODS)
    @pytest.mark.parametrize("size", [(640, 480), (480, 640), (1000, 400), (100, 75), (50, 200), (333, 777),
                                      (1280, 720), (160, 120)])
    @pytest.mark.parametrize("uv", [(0.3, 0.6), (0.75, 0.25)])
    def test_convention_mapping_addresses_content(self, method, size, uv):
        """Paint a dot; its centre mapped with to_net is where the dot lands in the fitted 320x240 image."""
        W, H = size
        f0 = fit_image(Image.new("RGB", size), method)
        if method == "crop":  # place the dot inside the visible crop
            rx0, ry0, rw, rh = f0.offset_x, f0.offset_y, NET_W / f0.scale_x, NET_H / f0.scale_y
        else:
            rx0, ry0, rw, rh = 0.0, 0.0, W, H
        s = max(3, math.ceil(4 / f0.scale_x), math.ceil(4 / f0.scale_y))
        s = min(s, int(min(rw, rh) // 4) or 1)
        x0 = int(rx0 + uv[0] * rw - s / 2)
        y0 = int(ry0 + uv[1] * rh - s / 2)
        a = np.zeros((H, W, 3), dtype=np.uint8)
        a[y0:y0 + s, x0:x0 + s] = 255
        f = fit_image(Image.fromarray(a), method)
        net = f.image[0].double()
        w = (net - 0.6).clamp_min(0)
        assert float(w.sum()) > 0, "dot vanished"
        ys, xs = torch.meshgrid(torch.arange(NET_H, dtype=torch.float64), torch.arange(NET_W, dtype=torch.float64),
                                indexing="ij")
        got = torch.stack([(w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()])
        centre = torch.tensor([[x0 + (s - 1) / 2, y0 + (s - 1) / 2]])
        want = f.to_net(centre)[0].double()
        assert float((got - want).abs().max()) < 0.35, (got, want)
        # and the net pixel at the mapped position is (nearly) the dot's brightest
        r, c = int(round(float(want[1]))), int(round(float(want[0])))
        assert float(net[r, c]) >= 0.9 * float(net.max())

    def test_pad_fills_grey(self):
        f = fit_image(Image.new("RGB", (400, 100), (0, 0, 0)), "pad")
        torch.testing.assert_close(f.image[:, 0, 160], torch.full((3,), 128 / 255))
        torch.testing.assert_close(f.image[:, 120, 160], torch.zeros(3))

    def test_crop_keeps_centre(self):
        a = np.zeros((100, 400, 3), dtype=np.uint8)
        a[:, :100] = 255  # left quarter white: outside the centred 133-pixel-wide crop
        f = fit_image(Image.fromarray(a), "crop")
        assert float(f.image.max()) < 0.05
        assert f.to_net(torch.tensor([[0.0, 50.0]]))[0, 0] == -0.5  # clamped onto the crop's border

    def test_one_pixel(self):
        for method in METHODS:
            f = fit_image(Image.new("RGB", (1, 1), (255, 255, 255)), method)
            assert f.image.shape == (3, NET_H, NET_W)
            xy = f.to_net(torch.tensor([[0.0, 0.0]]))
            r, c = int(xy[0, 1].round()), int(xy[0, 0].round())
            torch.testing.assert_close(f.image[:, r, c], torch.ones(3), atol=0.02, rtol=0)


class TestFittedImageToNet:
    def test_smoke(self):
        f = fit_image(Image.new("RGB", (640, 480)))
        torch.testing.assert_close(f.to_net(torch.tensor([[1.0, 1.0]])), torch.tensor([[0.25, 0.25]]))

    @pytest.mark.parametrize("N", [0, 1, 7])
    def test_cardinality(self, N):
        f = fit_image(Image.new("RGB", (500, 300)), "crop")
        out = f.to_net(torch.rand(N, 2) * 300)
        assert out.shape == (N, 2) and out.dtype == torch.float32

    def test_exception(self):
        f = fit_image(Image.new("RGB", (64, 48)))
        with pytest.raises((IndexError, RuntimeError)):
            f.to_net(torch.zeros(3))

    def test_convention_pixel_centres(self):
        """Integers address pixel centres: x_net = (x + 0.5) * 320 / W - 0.5 for resize."""
        f = fit_image(Image.new("RGB", (100, 60)))
        out = f.to_net(torch.tensor([[0.0, 0.0], [5.0, 7.0], [5.5, 7.5], [99.0, 59.0]]))
        want = torch.tensor([[(0.5) * 3.2 - 0.5, 0.5 * 4 - 0.5], [5.5 * 3.2 - 0.5, 7.5 * 4 - 0.5],
                             [6.0 * 3.2 - 0.5, 8.0 * 4 - 0.5], [99.5 * 3.2 - 0.5, 59.5 * 4 - 0.5]])
        torch.testing.assert_close(out, want)

    def test_clamped_into_grid(self):
        f = fit_image(Image.new("RGB", (100, 60)))
        out = f.to_net(torch.tensor([[-10.0, -10.0], [1e6, 1e6]]))
        torch.testing.assert_close(out, torch.tensor([[-0.5, -0.5], [NET_W - 0.5, NET_H - 0.5]]))

    @pytest.mark.parametrize("method", METHODS)
    def test_mapping_echo(self, method):
        f = fit_image(Image.new("RGB", (800, 450)), method)
        m = f.mapping()
        assert m["method"] == method and (m["net_width"], m["net_height"]) == (NET_W, NET_H)
        xy = torch.tensor([[123.0, 321.0]])
        x = (123.0 + 0.5 - m["offset_x"]) * m["scale_x"] - 0.5
        y = (321.0 + 0.5 - m["offset_y"]) * m["scale_y"] - 0.5
        torch.testing.assert_close(f.to_net(xy), torch.tensor([[x, y]]).clamp(-0.5, 319.5).float())
