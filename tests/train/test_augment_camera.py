"""Training's camera pipeline: no exposure change, JPEG from a quality range; the unseen pipeline for checks."""

from __future__ import annotations

import torch

from model.data.augment import TRAIN_JPEG_QUALITY, camera_shift, jpeg, unseen_camera


def _photos(seed=0, B=3):
    g = torch.Generator().manual_seed(seed)
    x = torch.linspace(0, 1, 64)
    base = (x[None, :] * x[:, None]).expand(3, 64, 64)
    return (base[None] * 0.8 + 0.1 + 0.05 * torch.rand(B, 3, 64, 64, generator=g)).clamp(0, 1)


def test_training_shift_keeps_exposure_and_range():
    img = _photos()
    out = camera_shift(img, torch.Generator().manual_seed(1), exposure=0.0, jpeg_quality=TRAIN_JPEG_QUALITY)
    assert out.shape == img.shape and out.min() >= 0 and out.max() <= 1
    # without an exposure jitter the mean brightness moves only through the tone curve, far less than e^0.5
    ratio = out.mean() / img.mean()
    assert 0.7 < ratio < 1.4 and not torch.equal(out, img)


def test_exposure_parameter_scales_the_jitter():
    img = _photos()
    a = camera_shift(img, torch.Generator().manual_seed(3), exposure=0.0)
    b = camera_shift(img, torch.Generator().manual_seed(3), exposure=0.5)
    assert (a - b).abs().max() > 0.01  # the same draws, only the exposure differs


def test_jpeg_quality_matters():
    img = torch.rand(1, 1, 64, 64, generator=torch.Generator().manual_seed(2)).expand(1, 3, 64, 64)  # grey detail
    lo, hi = jpeg(img, 10), jpeg(img, 95)
    assert (lo - img).abs().mean() > 2 * (hi - img).abs().mean()


def test_unseen_camera_changes_the_photo_in_range():
    img = _photos()
    out = unseen_camera(img, torch.Generator().manual_seed(5))
    assert out.shape == img.shape and out.min() >= 0 and out.max() <= 1
    assert (out - img).abs().mean() > 0.005
