"""model/nets/fast_vis.py: the polyphase full map is exact; windows with exact statistics equal the map; the
approximate statistics stay close."""

from __future__ import annotations

import pytest
import torch

from model.facade import map_patches
from model.nets.fast_vis import FastVisibility, polyphase_up_weights

CORNERS = torch.tensor([[-0.5, -0.5], [319.5, -0.5], [-0.5, 239.5], [319.5, 239.5]])


@pytest.fixture(scope="module")
def setup(tiny_model, tiny_image):
    est = tiny_model.estimator
    with torch.inference_mode():
        F_global = est.forward_features(tiny_image)
        ref = est.visibility(F_global)
    return FastVisibility(est.visibility_head), F_global, ref


def _pixels(B: int, n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(B, n, 2, generator=g) * torch.tensor([320.0, 240.0]) - 0.5
    return torch.cat([xy, CORNERS.expand(B, -1, -1), torch.tensor([[[8.0, 8.0], [159.6, 4.4]]]).expand(B, -1, -1)], 1)


class TestPolyphase:
    def test_up_conv_equivalence(self):
        g = torch.Generator().manual_seed(0)
        x, w = torch.randn(2, 5, 6, 7, generator=g), torch.randn(4, 5, 5, 5, generator=g)
        b = torch.randn(4, generator=g)
        ref = torch.nn.functional.conv2d(torch.nn.functional.interpolate(x, scale_factor=2, mode="nearest"), w, b,
                                         padding=2)
        W, B = polyphase_up_weights(w, b)
        out = torch.nn.functional.pixel_shuffle(torch.nn.functional.conv2d(x, W, B, padding=1), 2)
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)

    @pytest.mark.parametrize("direct", [True, False], ids=["direct-out-conv", "shifted-out-conv"])
    def test_full_map_exact(self, setup, direct):
        fv, F_global, ref = setup
        fv.out_direct, before = direct, fv.out_direct
        try:
            with torch.inference_mode():
                torch.testing.assert_close(fv.full(F_global), ref, rtol=0, atol=1e-5)
        finally:
            fv.out_direct = before


class TestWindows:
    @pytest.mark.parametrize("direct", [True, False], ids=["direct-out-conv", "shifted-out-conv"])
    def test_exact_stats_equal_the_map(self, setup, direct):
        fv, F_global, ref = setup
        xy = _pixels(F_global.shape[0], 20)
        fv.out_direct, before = direct, fv.out_direct
        try:
            with torch.inference_mode():
                patches = fv.at_pixels(F_global, xy, stats=fv.full_stats(F_global))
        finally:
            fv.out_direct = before
        assert patches.shape == (F_global.shape[0], xy.shape[1], 7, 7)
        torch.testing.assert_close(patches, map_patches(ref, xy), rtol=0, atol=1e-5)

    @pytest.mark.parametrize("how,tol", [("phase", 0.02), ("proxy", 0.15)])
    def test_approximate_stats_close(self, setup, how, tol):
        fv, F_global, ref = setup
        xy = _pixels(F_global.shape[0], 20, seed=1)
        with torch.inference_mode():
            R = fv.res(F_global)
            stats = fv.phase_stats(R) if how == "phase" else fv.proxy_stats(R)
            err = (fv.at_pixels(F_global, xy, stats=stats, R=R) - map_patches(ref, xy)).abs()
        assert err.max() < tol, float(err.max())

    def test_no_pixels(self, setup):
        fv, F_global, _ = setup
        with torch.inference_mode():
            assert fv.at_pixels(F_global, torch.zeros(F_global.shape[0], 0, 2)).shape == (F_global.shape[0], 0, 7, 7)
