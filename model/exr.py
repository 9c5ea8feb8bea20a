"""OpenEXR and PNG helpers for panoramas and masks (SPEC §2.2: float32 R, G, B channels, ZIP, linear, unclamped)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import OpenEXR
from PIL import Image

__all__ = ["write_exr", "read_exr", "exr_bytes", "exr_from_bytes", "write_mask_png", "read_mask_png", "HALF_MAX"]

HALF_MAX = 65504.0


def _channels(rgb: np.ndarray, half: bool) -> dict:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) array, got {rgb.shape}")
    rgb = np.nan_to_num(rgb.astype(np.float32), nan=0.0, posinf=np.finfo(np.float32).max, neginf=0.0)
    if half:
        rgb = np.clip(rgb, -HALF_MAX, HALF_MAX).astype(np.float16)
    return {c: np.ascontiguousarray(rgb[:, :, i]) for i, c in enumerate("RGB")}


def write_exr(path: str | os.PathLike, rgb: np.ndarray, half: bool = False) -> None:
    """Write an (H, W, 3) linear image as an EXR with R, G, B channels, ZIP compression.

    float32 by default (exact); ``half=True`` writes float16 clamped to +-65504. NaN -> 0.
    """
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, _channels(rgb, half)) as f:
        f.write(str(path))


def read_exr(path: str | os.PathLike) -> np.ndarray:
    """Read an EXR's R, G, B channels into an (H, W, 3) float32 array."""
    with OpenEXR.File(str(path), separate_channels=True) as f:
        ch = f.channels()
        try:
            return np.stack([np.asarray(ch[c].pixels, dtype=np.float32) for c in "RGB"], axis=-1)
        except KeyError as e:
            raise ValueError(f"{path}: EXR has no channel {e}; channels are {sorted(ch)}") from None


def exr_bytes(rgb: np.ndarray, half: bool = False) -> bytes:
    """The bytes of an EXR file holding ``rgb`` (see :func:`write_exr`)."""
    fd, name = tempfile.mkstemp(suffix=".exr")
    os.close(fd)
    try:
        write_exr(name, rgb, half=half)
        return Path(name).read_bytes()
    finally:
        os.unlink(name)


def exr_from_bytes(data: bytes) -> np.ndarray:
    """Decode EXR file bytes into an (H, W, 3) float32 array."""
    fd, name = tempfile.mkstemp(suffix=".exr")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        return read_exr(name)
    finally:
        os.unlink(name)


def write_mask_png(path: str | os.PathLike, mask: np.ndarray) -> None:
    """Write a boolean/0-1 (H, W) mask as an 8-bit single-channel PNG with 0 and 255."""
    m = (np.asarray(mask) > 0.5).astype(np.uint8) * 255
    Image.fromarray(m, mode="L").save(str(path))


def read_mask_png(path: str | os.PathLike) -> np.ndarray:
    """Read an 8-bit mask PNG as a float32 (H, W) array in {0, 1}."""
    return (np.asarray(Image.open(str(path)).convert("L")) > 127).astype(np.float32)
