"""Decoding uploaded photos and fitting them to the 320x240 network grid (SPEC §2.4)."""

from __future__ import annotations

import io
import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image, ImageOps, UnidentifiedImageError

from model.errors import InputError

__all__ = ["NET_W", "NET_H", "MAX_IMAGE_PIXELS", "IMAGE_FORMATS", "FittedImage", "decode_image", "fit_image",
           "load_image_tensor"]

NET_W, NET_H = 320, 240
MAX_IMAGE_PIXELS = 40_000_000
"""Uploads with more pixels than this are refused (decompression-bomb guard)."""
FIT_METHODS = ("resize", "crop", "pad")
IMAGE_FORMATS = ("JPEG", "PNG", "WEBP", "GIF", "BMP", "TIFF")
"""Decoders Pillow may use for uploads (JPEG includes the multi-picture MPO files of phones); no others are tried."""
PAD_CANVAS_MAX = 16_000_000
"""Largest letterbox canvas (pixels) built for fit="pad"; beyond it (extreme aspect ratios) it is built shrunk."""


@dataclass(frozen=True)
class FittedImage:
    """A photo fitted to the network grid and the mapping from uploaded-image pixels to it.

    Mapping (integer = pixel centre in both spaces): x_net = (x_img + 0.5 - offset_x) * scale_x - 0.5,
    likewise for y. ``method`` is "resize" (stretch the whole image to 320x240), "crop" (centre crop to 4:3, then
    resize; points outside the crop are clamped to its border) or "pad" (letterbox with grey, then resize).
    """

    image: torch.Tensor
    """(3, 240, 320) float32 in [0, 1], sRGB-encoded as uploaded."""
    width: int
    height: int
    method: str
    scale_x: float
    scale_y: float
    offset_x: float
    offset_y: float

    def to_net(self, xy_img: torch.Tensor) -> torch.Tensor:
        """(N, 2) uploaded-image coordinates -> (N, 2) network-grid coordinates, clamped into the grid."""
        xy = xy_img.to(torch.float32)
        x = (xy[:, 0] + 0.5 - self.offset_x) * self.scale_x - 0.5
        y = (xy[:, 1] + 0.5 - self.offset_y) * self.scale_y - 0.5
        return torch.stack([x.clamp(-0.5, NET_W - 0.5), y.clamp(-0.5, NET_H - 0.5)], dim=1)

    def mapping(self) -> dict:
        return {"method": self.method, "net_width": NET_W, "net_height": NET_H, "scale_x": self.scale_x,
                "scale_y": self.scale_y, "offset_x": self.offset_x, "offset_y": self.offset_y,
                "formula": "x_net = (x + 0.5 - offset_x) * scale_x - 0.5; y likewise"}


def decode_image(data: bytes, max_pixels: int = MAX_IMAGE_PIXELS) -> Image.Image:
    """Decode JPEG/PNG/WebP/... bytes into an RGB PIL image, EXIF orientation applied.

    Raises:
        InputError: empty data, not an image, truncated, too many pixels, or a degenerate size.
    """
    if not data:
        raise InputError("image: empty upload")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            im = Image.open(io.BytesIO(data), formats=IMAGE_FORMATS)
            w, h = im.size
            if w * h > max_pixels:
                raise InputError(f"image: {w}x{h} = {w * h} pixels exceeds the limit of {max_pixels}")
            im.load()
    except InputError:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning):
        raise InputError(f"image: too many pixels (decompression-bomb guard, limit {max_pixels})") from None
    except UnidentifiedImageError:
        raise InputError("image: not a recognised image format (JPEG, PNG or WebP expected; also read: "
                         f"{', '.join(IMAGE_FORMATS)})") from None
    except (OSError, SyntaxError, ValueError) as e:
        raise InputError(f"image: could not be decoded ({e}); truncated or corrupt file?") from None
    try:
        im = ImageOps.exif_transpose(im)
    except Exception:  # a broken EXIF block must not fail the request
        pass
    if im.mode in ("I;16", "I;16B", "I;16L", "I"):
        a = np.asarray(im, dtype=np.float64)
        # 16-bit modes always scale by 65535 (a dark 16-bit image must stay dark); only 32-bit "I" is ambiguous
        a = a / (65535.0 if im.mode.startswith("I;16") or a.max() > 255 else 255.0)
        im = Image.fromarray((np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8), mode="L")
    if im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info):
        im = im.convert("RGBA")
        bg = Image.new("RGBA", im.size, (255, 255, 255, 255))
        im = Image.alpha_composite(bg, im)
    im = im.convert("RGB")
    if im.width < 1 or im.height < 1:
        raise InputError("image: has no pixels")
    return im


def _letterbox(im: Image.Image, pw: int, ph: int, x0: int, y0: int) -> Image.Image:
    """``im`` pasted at (x0, y0) on a grey pw x ph canvas, built at most PAD_CANVAS_MAX pixels large.

    A larger canvas (a 100000x1 upload pads to 100000x75000) is built shrunk by a common factor; after the resize
    to 320x240 the content is then misplaced by under 1/8 of a network pixel.
    """
    f = math.sqrt(pw * ph / PAD_CANVAS_MAX)
    if f > 1.0:
        im = im.resize((max(1, round(im.width / f)), max(1, round(im.height / f))), Image.LANCZOS)
        pw, ph, x0, y0 = max(1, round(pw / f)), max(1, round(ph / f)), round(x0 / f), round(y0 / f)
    canvas = Image.new("RGB", (pw, ph), (128, 128, 128))
    canvas.paste(im, (x0, y0))
    return canvas


def fit_image(im: Image.Image, method: str = "resize") -> FittedImage:
    """Fit an RGB image to the 320x240 network grid (see :class:`FittedImage` for the mapping)."""
    if method not in FIT_METHODS:
        raise InputError(f"fit: unknown method {method!r}; expected one of {FIT_METHODS}")
    W, H = im.size
    ox = oy = 0.0
    src, (sw, sh) = im, im.size  # sw x sh: the region mapped onto the grid, in uploaded pixels
    if method == "crop":
        cw, ch = (W, round(W * 3 / 4)) if W * 3 <= H * 4 else (round(H * 4 / 3), H)
        cw, ch = max(1, min(cw, W)), max(1, min(ch, H))
        ox, oy = (W - cw) // 2, (H - ch) // 2
        src, sw, sh = im.crop((ox, oy, ox + cw, oy + ch)), cw, ch
    elif method == "pad":
        pw, ph = (W, math.ceil(W * 3 / 4)) if W * 3 >= H * 4 else (math.ceil(H * 4 / 3), H)
        ox, oy = -((pw - W) // 2), -((ph - H) // 2)
        src, sw, sh = _letterbox(im, pw, ph, int(-ox), int(-oy)), pw, ph
    net = src.resize((NET_W, NET_H), Image.BICUBIC if src.width * src.height < NET_W * NET_H else Image.LANCZOS)
    t = torch.from_numpy(np.asarray(net, dtype=np.float32).copy()).permute(2, 0, 1) / 255.0
    return FittedImage(image=t.contiguous(), width=W, height=H, method=method, scale_x=NET_W / sw,
                       scale_y=NET_H / sh, offset_x=float(ox), offset_y=float(oy))


def load_image_tensor(path) -> torch.Tensor:
    """Read a 320x240 photo from disk as (3, 240, 320) float in [0, 1] (other sizes are resized)."""
    im = Image.open(path).convert("RGB")
    if im.size != (NET_W, NET_H):
        im = im.resize((NET_W, NET_H), Image.BICUBIC)
    return torch.from_numpy(np.asarray(im, dtype=np.float32).copy()).permute(2, 0, 1) / 255.0
