"""Clean photos: Intel Open Image Denoise (PyPI ``pyoidn``) guided by albedo and normal AOVs.

The photo's path-tracing noise is removed before it is tone-mapped, so no lighting condition is marked by its
noise (SPEC §3 "Clean photos"). The AOVs are rendered with enough samples to be treated as noise-free
(``clean_aux``), which keeps texture edges that the colour image alone would let the denoiser blur.
"""

from __future__ import annotations

import numpy as np

__all__ = ["denoise", "denoise_probe", "noise_level", "relative_error"]


def denoise(img: np.ndarray, albedo: np.ndarray | None = None, normal: np.ndarray | None = None) -> np.ndarray:
    """Denoised linear HDR image (H, W, 3) float32, non-negative. Pixels the albedo marks as sky (albedo and normal
    both 0) keep their rendered value: the sky is evaluated analytically and carries no path-tracing noise."""
    import pyoidn

    c = np.ascontiguousarray(np.clip(np.asarray(img, np.float32), 0.0, None))
    if albedo is None or normal is None:
        out = pyoidn.denoise(c, hdr=True, quality="high")
        return np.clip(out, 0.0, None).astype(np.float32)
    a = np.ascontiguousarray(np.asarray(albedo, np.float32))
    n = np.ascontiguousarray(np.asarray(normal, np.float32))
    out = pyoidn.denoise(c, a, n, hdr=True, clean_aux=True, quality="high")
    sky = (np.abs(n).sum(-1) == 0) & (a.sum(-1) == 0)
    out = np.where(sky[..., None], c, out)
    return np.clip(out, 0.0, None).astype(np.float32)


def denoise_probe(radiance: np.ndarray, surface: np.ndarray) -> np.ndarray:
    """A probe's local panorama (64, 128, 3) linear radiance without the sun splat, denoised by OIDN (no guides) on
    its surface pixels (``surface`` (64, 128) bool, the probe's hit mask); its sky pixels, evaluated analytically,
    keep their rendered value. The sun is splatted after this (``generate.probe_labels``)."""
    r = np.asarray(radiance, np.float32)
    m = np.asarray(surface, bool)
    if not m.any():
        return r.copy()
    return np.where(m[..., None], denoise(r), r).astype(np.float32)


def noise_level(linear_rgb: np.ndarray) -> float:
    """``mean|x − OIDN(x)| / mean(OIDN(x))`` of a linear RGB image (the measure of ``shared/tools/noise_level.py``:
    OIDN without AOVs on the 8-bit photo decoded to linear)."""
    import pyoidn

    x = np.ascontiguousarray(np.asarray(linear_rgb, np.float32))
    d = pyoidn.denoise(x)
    return float(np.abs(x - d).mean() / max(float(d.mean()), 1e-6))


def relative_error(img: np.ndarray, ref: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean absolute error over mean reference value (linear RGB), optionally over a pixel mask (H, W)."""
    img, ref = np.asarray(img, np.float64), np.asarray(ref, np.float64)
    if mask is not None:
        m = np.asarray(mask, bool)
        if not m.any():
            return float("nan")
        img, ref = img[m], ref[m]
    return float(np.abs(img - ref).mean() / max(float(ref.mean()), 1e-12))
