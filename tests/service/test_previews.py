"""service/previews.py and service/encoding.py: sphere relighting, PNGs, content negotiation, angle wrap."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
from PIL import Image

from model.lighting.panorama import PANO_H, PANO_W, dir_to_pixel, pano_directions, solid_angle
from service.encoding import json_safe, wants_exr
from service.outputs import wrap_deg
from service.previews import diffuse_sphere, mask_png, panorama_png, sphere_normals, sphere_png


def exact_sphere(P: torch.Tensor, size: int = 64) -> torch.Tensor:
    d = pano_directions(PANO_H, dtype=torch.float64).reshape(-1, 3)
    w = P.double().reshape(3, -1) * solid_angle(PANO_H, dtype=torch.float64).reshape(1, -1)
    n, _ = sphere_normals(size)
    return ((n.double().reshape(-1, 3) @ d.T).clamp_min(0) @ w.T).T.reshape(3, size, size) / math.pi


class TestDiffuseSphere:
    def test_uniform_light(self):
        L, inside = diffuse_sphere(torch.ones(3, PANO_H, PANO_W))
        assert L.shape == (3, 64, 64)
        torch.testing.assert_close(L[:, inside], torch.ones(3, int(inside.sum())), atol=5e-3, rtol=0)
        assert (L[:, ~inside] == 0).all()

    def test_against_per_pixel_integration(self):
        g = torch.Generator().manual_seed(0)
        P = torch.rand(3, PANO_H, PANO_W, generator=g) * 2
        P[:, 12, 40] = 5000.0  # a sun
        L, _ = diffuse_sphere(P)
        ref = exact_sphere(P)
        assert (L.double() - ref).abs().max() / ref.max() < 5e-3

    def test_convention_light_to_the_right(self):
        # a light at az = +90 deg (camera right) lights the right half of the sphere as the camera sees it
        P = torch.zeros(3, PANO_H, PANO_W)
        r, c = dir_to_pixel(torch.tensor([1.0, 0.0, 0.0]))
        P[:, r, c] = 1000.0
        L, _ = diffuse_sphere(P)
        assert L[:, :, 40:].sum() > 0 and L[:, :, :24].sum() == 0
        # and a light overhead lights the top
        P = torch.zeros(3, PANO_H, PANO_W)
        P[:, 0, :] = 10.0
        L, _ = diffuse_sphere(P)
        assert L[0, 5:20].sum() > L[0, 44:59].sum()

    def test_pngs(self):
        P = torch.rand(3, 32, PANO_W)
        im = Image.open(io.BytesIO(sphere_png(P, size=48)))
        assert im.size == (48, 48) and im.mode == "RGBA"
        assert np.asarray(im)[0, 0, 3] == 0 and np.asarray(im)[24, 24, 3] == 255
        assert Image.open(io.BytesIO(panorama_png(P))).size == (128, 32)
        assert Image.open(io.BytesIO(panorama_png(torch.full((3, 4, 4), float("nan"))))).size == (4, 4)
        m = Image.open(io.BytesIO(mask_png(torch.tensor([[0.0, 1.0]]))))
        assert m.mode == "L" and list(np.asarray(m)[0]) == [0, 255]


class TestEncoding:
    @pytest.mark.parametrize("accept, expected", [
        (None, False), ("*/*", False), ("application/json", False), ("image/x-exr", True),
        ("image/x-exr, application/json", True), ("application/json, image/x-exr", False),
        ("application/json;q=0.5, image/x-exr", True), ("image/x-exr;q=0", False), ("image/x-exr;q=bad", False),
    ])
    def test_wants_exr(self, accept, expected):
        assert wants_exr(accept) is expected

    def test_wrap_deg(self):
        assert [wrap_deg(a) for a in (0.0, 180.0, -180.0, 181.0, -181.0, 720.0, 1e6)] == pytest.approx(
            [0.0, 180.0, 180.0, -179.0, 179.0, 0.0, (1e6 + 180) % 360 - 180])

    def test_json_safe(self):
        assert json_safe({"a": [float("nan"), float("inf"), 1.5], "b": torch.tensor([float("-inf")])}) == {
            "a": [0.0, 3.4028234663852886e38, 1.5], "b": [-3.4028234663852886e38]}
