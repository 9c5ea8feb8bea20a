"""model/lighting/relight.py: the one sphere relighting, shared by the evaluation metrics and the service previews."""

from __future__ import annotations

import math

import pytest
import torch

from model.eval import metrics
from model.lighting import DOME_H, PANO_H, PANO_W, dir_to_pixel, relight_sphere, relight_sphere_image
from service.previews import diffuse_sphere


def test_constant_environment():
    out, inside = relight_sphere(torch.full((2, 3, PANO_H, PANO_W), 2.0), "diffuse", size=16, albedo=0.5)
    assert out.shape == (2, 3, int(inside.sum()))
    torch.testing.assert_close(out, torch.full_like(out, 1.0), atol=1e-2, rtol=0)


def test_sun_counts_exactly():
    """One bright pixel toward the viewer: the sphere's centre shows albedo/pi * L * Omega * cos."""
    P = torch.zeros(1, 3, PANO_H, PANO_W)
    r, c = dir_to_pixel(torch.tensor([0.0, -1.0, 0.0]))
    P[0, :, r, c] = 1000.0
    img, inside = relight_sphere_image(P[0], "diffuse", size=33)
    from model.lighting import pano_directions, solid_angle
    d = pano_directions(PANO_H)[r, c]
    expect = 1000.0 * float(solid_angle(PANO_H)[r, c]) * max(0.0, float(-d[1])) / math.pi
    assert img[0, 16, 16].item() == pytest.approx(expect, rel=1e-3)
    assert (img[:, ~inside] == 0).all()


def test_service_and_metrics_render_the_same_sphere():
    g = torch.Generator().manual_seed(1)
    P = torch.rand(1, 3, PANO_H, PANO_W, generator=g) * 3
    ours, inside = diffuse_sphere(P[0], size=24)
    theirs, inside2 = metrics.render_sphere(P, "diffuse", size=24)
    assert torch.equal(inside, inside2)
    torch.testing.assert_close(ours[:, inside] * metrics.DIFFUSE_ALBEDO, theirs[0], rtol=1e-5, atol=1e-6)


def test_dome_and_bad_shapes():
    out, _ = relight_sphere(torch.ones(1, 3, DOME_H, PANO_W), "glossy", size=8)
    assert torch.isfinite(out).all()
    with pytest.raises(ValueError, match="kind"):
        relight_sphere(torch.ones(1, 3, PANO_H, PANO_W), "mirror")
    with pytest.raises(ValueError, match="expected panoramas"):
        relight_sphere(torch.ones(3, PANO_H, PANO_W))
