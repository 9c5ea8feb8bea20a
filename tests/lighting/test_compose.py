"""Composition of decoded parts (SPEC §1): compose_global, pad_dome, compose_local."""

from __future__ import annotations

import math

import pytest
import torch

from model.lighting.compose import compose_global, compose_local, pad_dome
from model.lighting.frame import elaz_to_dir
from model.lighting.sun import sun_mask


def _rand(*shape, seed=0):
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed))


class TestComposeGlobal:
    def test_smoke(self):
        P_sky, P_sun = torch.ones(1, 3, 32, 128), torch.full((1, 3, 32, 128), 5.0)
        M = torch.zeros(1, 1, 32, 128)
        torch.testing.assert_close(compose_global(P_sky, torch.zeros_like(P_sun), M), P_sky)

    @pytest.mark.parametrize("B", [1, 2, 3])
    def test_cardinality(self, B):
        out = compose_global(_rand(B, 3, 32, 128), _rand(B, 3, 32, 128, seed=1), torch.zeros(B, 1, 32, 128))
        assert out.shape == (B, 3, 32, 128)

    def test_exception(self):
        with pytest.raises(RuntimeError):
            compose_global(torch.zeros(1, 3, 32, 128), torch.zeros(1, 3, 32, 64), torch.zeros(1, 1, 32, 128))

    def test_convention_sun_patch(self):
        """Inside M_sun the sun decoder's output replaces the sky; outside, the sky is kept (P_sun is 0 there)."""
        s = elaz_to_dir(torch.tensor([math.radians(40.0)]), torch.tensor([math.radians(-30.0)]))
        M = sun_mask(s)
        P_sky = _rand(1, 3, 32, 128) + 1.0
        P_sun = 100.0 * M.expand(1, 3, 32, 128)
        out = compose_global(P_sky, P_sun, M)
        inside = M.expand_as(out).bool()
        torch.testing.assert_close(out[inside], P_sun[inside])
        torch.testing.assert_close(out[~inside], P_sky[~inside])


class TestPadDome:
    def test_smoke(self):
        out = pad_dome(torch.ones(1, 3, 32, 128))
        assert out.shape == (1, 3, 64, 128)

    @pytest.mark.parametrize("shape", [(1, 3, 32, 128), (4, 1, 32, 128), (3, 32, 128)])
    def test_cardinality(self, shape):
        out = pad_dome(torch.rand(shape))
        assert out.shape == (*shape[:-2], 64, 128)

    @pytest.mark.parametrize("shape", [(1, 3, 64, 128), (1, 3, 31, 128)])
    def test_exception(self, shape):
        with pytest.raises(ValueError, match="32"):
            pad_dome(torch.rand(shape))

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
    def test_convention_dome_is_upper_rows(self, dtype):
        """The dome becomes rows 0..31 unchanged; rows 32..63 (below the horizon) are zero."""
        x = _rand(2, 3, 32, 128).to(dtype)
        out = pad_dome(x)
        assert out.dtype == dtype
        assert torch.equal(out[..., :32, :], x)
        assert float(out[..., 32:, :].abs().sum()) == 0


class TestComposeLocal:
    def test_smoke(self):
        out = compose_local(torch.ones(1, 3, 32, 128), torch.zeros(1, 3, 64, 128), torch.zeros(1, 1, 64, 128))
        assert out.shape == (1, 3, 64, 128)

    @pytest.mark.parametrize("N", [1, 2, 5])
    @pytest.mark.parametrize("H", [32, 64])
    def test_cardinality(self, N, H):
        out = compose_local(_rand(N, 3, H, 128), _rand(N, 3, 64, 128), _rand(N, 1, 64, 128))
        assert out.shape == (N, 3, 64, 128)

    def test_exception(self):
        with pytest.raises((RuntimeError, ValueError)):
            compose_local(torch.zeros(1, 3, 40, 128), torch.zeros(1, 3, 64, 128), torch.zeros(1, 1, 64, 128))

    def test_convention_silhouette(self):
        """M_sil = 1 (local geometry) shows P_app; M_sil = 0 (sky visible) shows pad(P_global)."""
        P_g = _rand(2, 3, 32, 128) + 1.0
        P_app = _rand(2, 3, 64, 128, seed=3) + 10.0
        M = (_rand(2, 1, 64, 128, seed=4) > 0.5).float()
        out = compose_local(P_g, P_app, M)
        want = torch.where(M.bool(), P_app, pad_dome(P_g))
        torch.testing.assert_close(out, want)
        # below the horizon without geometry there is nothing: zero
        assert float(out[..., 32:, :][(1 - M[..., 32:, :]).bool().expand(2, 3, 32, 128)].abs().sum()) == 0

    def test_padded_and_dome_inputs_agree(self):
        P_g, P_app, M = _rand(1, 3, 32, 128), _rand(1, 3, 64, 128, seed=1), _rand(1, 1, 64, 128, seed=2)
        torch.testing.assert_close(compose_local(P_g, P_app, M), compose_local(pad_dome(P_g), P_app, M))

    def test_soft_mask_blends(self):
        P_g, P_app = torch.full((1, 3, 32, 128), 2.0), torch.full((1, 3, 64, 128), 6.0)
        out = compose_local(P_g, P_app, torch.full((1, 1, 64, 128), 0.25))
        torch.testing.assert_close(out[..., :32, :], torch.full((1, 3, 32, 128), 3.0))
        torch.testing.assert_close(out[..., 32:, :], torch.full((1, 3, 32, 128), 1.5))
