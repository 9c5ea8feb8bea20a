"""Decoding uploaded photos and fitting them to the 320x240 network grid (SPEC §2.4)."""

from __future__ import annotations

import io
import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image, ImageOps, UnidentifiedImageError

from model.config import IMAGE_H as NET_H
from model.config import IMAGE_W as NET_W
from model.errors import InputError

__all__ = ["NET_W", "NET_H", "MAX_IMAGE_PIXELS", "MAX_ASPECT_RATIO", "IMAGE_FORMATS", "FittedImage", "decode_image",
           "fit_image", "decode_fitted", "load_image_tensor"]

# NET_W x NET_H = 320 x 240: the network's input grid, model.config's IMAGE_W x IMAGE_H.
MAX_IMAGE_PIXELS = 40_000_000
"""Uploads with more pixels than this are refused (decompression-bomb guard)."""
MAX_ASPECT_RATIO = 32.0
"""Default limit of :func:`decode_fitted` on the longer side over the shorter one (a 40,000,000x1 strip is refused
from its header)."""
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


def _open_checked(data: bytes, max_pixels: int, max_aspect: float | None = None) -> Image.Image:
    """Parse an upload's header (nothing decoded yet) and check its size: pixel count and, if given, aspect ratio.

    Raises:
        InputError: empty data, not an image of IMAGE_FORMATS, too many pixels, too extreme an aspect ratio.
    """
    if not data:
        raise InputError("image: empty upload")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            im = Image.open(io.BytesIO(data), formats=IMAGE_FORMATS)
    except (Image.DecompressionBombError, Image.DecompressionBombWarning):
        raise InputError(f"image: too many pixels (decompression-bomb guard, limit {max_pixels})") from None
    except UnidentifiedImageError:
        raise InputError("image: not a recognised image format (JPEG, PNG or WebP expected; also read: "
                         f"{', '.join(IMAGE_FORMATS)})") from None
    except (OSError, SyntaxError, ValueError) as e:
        raise InputError(f"image: could not be decoded ({str(e)[:80]}); truncated or corrupt file?") from None
    w, h = im.size
    if w < 1 or h < 1:
        raise InputError("image: has no pixels")
    if w * h > max_pixels:
        raise InputError(f"image: {w}x{h} = {w * h} pixels exceeds the limit of {max_pixels}")
    if max_aspect is not None and max(w, h) > max_aspect * min(w, h):
        raise InputError(f"image: {w}x{h} has an aspect ratio of {max(w, h) / min(w, h):,.1f}:1, beyond the "
                         f"limit of {max_aspect:g}:1 (longest side over shortest)")
    return im


def _load(im: Image.Image, max_pixels: int) -> None:
    """Decode the pixels of an opened upload (its first frame), mapping every failure to an InputError."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            im.load()
    except (Image.DecompressionBombError, Image.DecompressionBombWarning):
        raise InputError(f"image: too many pixels (decompression-bomb guard, limit {max_pixels})") from None
    except (OSError, SyntaxError, ValueError) as e:
        raise InputError(f"image: could not be decoded ({str(e)[:80]}); truncated or corrupt file?") from None


def _oriented(im: Image.Image) -> Image.Image:
    """EXIF orientation applied (a broken EXIF block leaves the image as stored)."""
    try:
        return ImageOps.exif_transpose(im)
    except Exception:  # a broken EXIF block must not fail the request
        return im


def _to_rgb(im: Image.Image) -> Image.Image:
    """Any Pillow mode -> RGB: 16/32-bit grey scaled to 8 bits, transparency composited on white."""
    if im.mode in ("I;16", "I;16B", "I;16L", "I"):
        a = np.asarray(im, dtype=np.float64)
        # 16-bit modes always scale by 65535 (a dark 16-bit image must stay dark); only 32-bit "I" is ambiguous
        a = a / (65535.0 if im.mode.startswith("I;16") or a.max() > 255 else 255.0)
        im = Image.fromarray((np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8), mode="L")
    if im.mode in ("RGBA", "LA", "PA") or (im.mode == "P" and "transparency" in im.info):
        im = im.convert("RGBA")
        bg = Image.new("RGBA", im.size, (255, 255, 255, 255))
        im = Image.alpha_composite(bg, im)
    return im.convert("RGB")


def decode_image(data: bytes, max_pixels: int = MAX_IMAGE_PIXELS) -> Image.Image:
    """Decode JPEG/PNG/WebP/... bytes into an RGB PIL image, EXIF orientation applied.

    Raises:
        InputError: empty data, not an image, truncated, too many pixels, or a degenerate size.
    """
    im = _open_checked(data, max_pixels)
    _load(im, max_pixels)
    im = _to_rgb(_oriented(im))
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


FIT_OVERSAMPLE = 2
""":func:`decode_fitted` keeps at least this many decoded pixels per network pixel along each axis before the final
resample (a JPEG is decoded at 1/2, 1/4 or 1/8 scale, other formats are box-reduced right after decoding)."""
_TRANSPOSE = {2: Image.Transpose.FLIP_LEFT_RIGHT, 3: Image.Transpose.ROTATE_180, 4: Image.Transpose.FLIP_TOP_BOTTOM,
              5: Image.Transpose.TRANSPOSE, 6: Image.Transpose.ROTATE_270, 7: Image.Transpose.TRANSVERSE,
              8: Image.Transpose.ROTATE_90}


def _fit_region(W: int, H: int, method: str) -> tuple[int, int, int, int]:
    """(offset_x, offset_y, width, height) of the region of a W x H image mapped onto the grid (see fit_image)."""
    if method == "crop":
        cw, ch = (W, round(W * 3 / 4)) if W * 3 <= H * 4 else (round(H * 4 / 3), H)
        cw, ch = max(1, min(cw, W)), max(1, min(ch, H))
        return (W - cw) // 2, (H - ch) // 2, cw, ch
    if method == "pad":
        pw, ph = (W, math.ceil(W * 3 / 4)) if W * 3 >= H * 4 else (math.ceil(H * 4 / 3), H)
        return -((pw - W) // 2), -((ph - H) // 2), pw, ph
    return 0, 0, W, H


def _orientation(im: Image.Image) -> int:
    try:
        o = int(im.getexif().get(0x0112, 1))
    except Exception:  # a broken EXIF block counts as none
        return 1
    return o if o in _TRANSPOSE else 1


def decode_fitted(data: bytes, method: str = "resize", max_pixels: int = MAX_IMAGE_PIXELS,
                  max_aspect: float | None = MAX_ASPECT_RATIO) -> FittedImage:
    """Decode an upload straight to the 320x240 grid, at a cost bounded by the output rather than the upload.

    The header is checked first (pixel count, aspect ratio: InputError beyond them). Each axis is then reduced by
    the largest integer factor that leaves at least FIT_OVERSAMPLE decoded pixels per network pixel of the fitted
    region: JPEGs decode at 1/2, 1/4 or 1/8 scale (DCT scaling), other formats are box-reduced right after
    decoding; EXIF orientation, mode conversion and the fit run on the reduced image. The mapping (width, height,
    scale, offset) is that of :func:`fit_image` on the full upload; an image too small to reduce gives exactly the
    result of ``fit_image(decode_image(data), method)``.
    """
    if method not in FIT_METHODS:
        raise InputError(f"fit: unknown method {str(method)[:20]!r}; expected one of {FIT_METHODS}")
    im = _open_checked(data, max_pixels, max_aspect)
    w, h = im.size
    orient = _orientation(im)
    swap = orient in (5, 6, 7, 8)
    W, H = (h, w) if swap else (w, h)
    ox, oy, sw, sh = _fit_region(W, H, method)
    kx, ky = max(1, sw // (FIT_OVERSAMPLE * NET_W)), max(1, sh // (FIT_OVERSAMPLE * NET_H))
    if method == "pad":
        kx = ky = min(kx, ky)
    if kx == 1 and ky == 1:
        _load(im, max_pixels)
        return fit_image(_to_rgb(_oriented(im)), method)
    rkx, rky = (ky, kx) if swap else (kx, ky)  # in the stored image's axes
    im.draft(im.mode, (max(1, -(-w // rkx)), max(1, -(-h // rky))))  # JPEG: decode at a reduced DCT scale
    _load(im, max_pixels)
    scale = max(1, round(w / im.width))
    if im.mode in ("P", "PA"):
        im = im.convert("RGBA" if im.mode == "PA" or "transparency" in im.info else "RGB")
    elif im.mode == "1":
        im = im.convert("L")
    elif im.mode.startswith("I;16"):
        im = im.convert("I")
    fx, fy = max(1, rkx // scale), max(1, rky // scale)
    if fx > 1 or fy > 1:
        im = im.reduce((fx, fy))
    tx, ty = scale * fx, scale * fy
    if orient != 1:
        im = im.transpose(_TRANSPOSE[orient])
    if swap:
        tx, ty = ty, tx
    im = _to_rgb(im)
    if method == "pad":
        src = _letterbox(im, max(1, round(sw / tx)), max(1, round(sh / ty)), round(-ox / tx), round(-oy / ty))
        box = None
    else:
        src, box = im, (ox / tx, oy / ty, min(im.width, (ox + sw) / tx), min(im.height, (oy + sh) / ty))
    bw, bh = (src.width, src.height) if box is None else (box[2] - box[0], box[3] - box[1])
    net = src.resize((NET_W, NET_H), Image.BICUBIC if bw * bh < NET_W * NET_H else Image.LANCZOS, box=box)
    t = torch.from_numpy(np.asarray(net, dtype=np.float32).copy()).permute(2, 0, 1) / 255.0
    return FittedImage(image=t.contiguous(), width=W, height=H, method=method, scale_x=NET_W / sw,
                       scale_y=NET_H / sh, offset_x=float(ox), offset_y=float(oy))
