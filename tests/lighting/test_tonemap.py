"""HDR log compression (SPEC §2.5), display tone mapping, sRGB and the radiometric distortion."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from model.lighting.tonemap import H_MAX, MU, T_MAX, display_tonemap, inverse_tonemap, radiometric_distortion, \
    sample_distortion, srgb_decode, srgb_encode, tonemap

DTYPES = [torch.float32, torch.bfloat16]
SPECIAL = [0.0, 1e-30, 1e-8, 1e-4, 0.5, 1.0, 100.0, H_MAX, 1e6, 1e12, 1e30, 3e38]
"""Points the brief names (0, tiny, 1, H_max, beyond), sorted."""


def _grid(lo: float, hi: float, n: int = 4001) -> torch.Tensor:
    """Sorted float64 grid with 0, log-spaced tiny values and linear values up to hi."""
    return torch.cat([torch.zeros(1, dtype=torch.float64), torch.logspace(-12, math.log10(hi), n, dtype=torch.float64),
                      torch.linspace(lo, hi, n, dtype=torch.float64)]).sort().values


class TestConstants:
    def test_convention(self):
        assert MU == 16.0 and T_MAX == 4.5
        assert H_MAX == pytest.approx(((1 + MU) ** T_MAX - 1) / MU, rel=1e-12)
        assert 2.1e4 < H_MAX < 2.2e4


class TestTonemap:
    def test_smoke(self):
        torch.testing.assert_close(tonemap(torch.tensor([0.0, 1.0])), torch.tensor([0.0, math.log(17) / math.log(17)]))

    @pytest.mark.parametrize("shape", [(), (3,), (2, 3, 32, 128)])
    @pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16, torch.float64])
    def test_cardinality(self, shape, dtype):
        out = tonemap(torch.rand(shape).to(dtype))
        assert out.shape == shape and out.dtype == dtype

    def test_convention_formula(self):
        H = torch.tensor([0.0, 1e-3, 0.5, 1.0, 7.0, 300.0, H_MAX], dtype=torch.float64)
        want = torch.log1p(MU * H) / math.log1p(MU)
        torch.testing.assert_close(tonemap(H.float()), want.float(), rtol=1e-6, atol=1e-7)
        assert float(tonemap(torch.tensor(H_MAX))) == pytest.approx(T_MAX, rel=1e-6)

    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("clamp", [True, False])
    def test_special_values_finite_and_monotone(self, dtype, clamp):
        H = torch.tensor(SPECIAL, dtype=torch.float32).to(dtype)
        T = tonemap(H, clamp=clamp).float()
        assert torch.isfinite(T).all(), T
        assert (T[1:] >= T[:-1]).all(), T
        assert float(T[0]) == 0.0 and float(T[2]) > 0.0  # 0 -> 0; 1e-8 is still above 0
        if clamp:
            assert (T <= T_MAX + 1e-6).all()

    @pytest.mark.parametrize("dtype", DTYPES)
    @pytest.mark.parametrize("clamp", [True, False])
    def test_monotone_dense(self, dtype, clamp):
        H = _grid(0.0, H_MAX).to(dtype)
        H = torch.cat([H, torch.tensor([H_MAX * 1.0001, 1e5, 1e7, 1e20, 1e38], dtype=dtype)])
        T = tonemap(H, clamp=clamp)
        assert torch.isfinite(T.float()).all()
        assert (T[1:] >= T[:-1]).all()

    def test_strictly_increasing_float32(self):
        H = torch.logspace(-8, math.log10(H_MAX), 300)
        T = tonemap(H)
        assert (T[1:] > T[:-1]).all()

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_beyond_h_max(self, dtype):
        """Labels: clamped to H_MAX (T = T_MAX); unclamped (files) stays finite, above T_MAX, and increasing."""
        H = torch.tensor([H_MAX, 1e6, 1e30, float("inf")]).to(dtype)
        Tc = tonemap(H).float()
        torch.testing.assert_close(Tc, torch.full((4,), T_MAX), rtol=1e-2 if dtype == torch.bfloat16 else 1e-6, atol=0)
        Tu = tonemap(H, clamp=False).float()
        assert torch.isfinite(Tu).all() and (Tu[1:] > T_MAX).all() and (Tu[1:] >= Tu[:-1]).all(), Tu

    @pytest.mark.parametrize("clamp", [True, False])
    def test_nan_negative_inf(self, clamp):
        T = tonemap(torch.tensor([float("nan"), -1.0, -float("inf"), float("inf")]), clamp=clamp)
        assert torch.isfinite(T).all()
        assert T[:3].tolist() == [0.0, 0.0, 0.0]

    @given(a=st.floats(0.0, 1e7), b=st.floats(0.0, 1e7))
    def test_monotone_pairs(self, a, b):
        lo, hi = min(a, b), max(a, b)
        for dtype in DTYPES:
            for clamp in (True, False):
                t = tonemap(torch.tensor([lo, hi]).to(dtype), clamp=clamp)
                assert t[0] <= t[1]

    def test_gradient_finite_at_zero(self):
        H = torch.tensor([0.0, 1e-8, 1.0, H_MAX / 2], requires_grad=True)
        tonemap(H).sum().backward()
        assert torch.isfinite(H.grad).all() and (H.grad > 0).all()


class TestInverseTonemap:
    def test_smoke(self):
        torch.testing.assert_close(inverse_tonemap(torch.tensor([0.0, 1.0])), torch.tensor([0.0, 1.0]))

    @pytest.mark.parametrize("shape", [(), (4,), (2, 3, 64, 128)])
    @pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float64])
    def test_cardinality(self, shape, dtype):
        out = inverse_tonemap(torch.rand(shape).to(dtype))
        assert out.shape == shape and out.dtype == dtype

    def test_convention_formula(self):
        T = torch.linspace(0, T_MAX, 50, dtype=torch.float64)
        want = ((1 + MU) ** T - 1) / MU
        torch.testing.assert_close(inverse_tonemap(T.float()), want.float(), rtol=2e-6, atol=1e-7)

    @given(H=st.floats(0.0, H_MAX))
    def test_round_trip_float32(self, H):
        h = torch.tensor([H], dtype=torch.float32)
        torch.testing.assert_close(inverse_tonemap(tonemap(h)), h, rtol=1e-5, atol=1e-7)

    @given(H=st.floats(0.0, H_MAX))
    def test_round_trip_bfloat16(self, H):
        h = torch.tensor([H], dtype=torch.float32).to(torch.bfloat16)
        back = inverse_tonemap(tonemap(h))
        assert back.dtype == torch.bfloat16
        torch.testing.assert_close(back.float(), h.float(), rtol=5e-2, atol=1e-6)

    def test_round_trip_dense_float32(self):
        H = _grid(0.0, H_MAX).float()
        torch.testing.assert_close(inverse_tonemap(tonemap(H)), H, rtol=1e-5, atol=1e-7)

    @given(T=st.floats(0.0, T_MAX))
    def test_forward_of_inverse(self, T):
        t = torch.tensor([T])
        torch.testing.assert_close(tonemap(inverse_tonemap(t)), t, rtol=1e-5, atol=1e-6)

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_convention_clamps_at_t_max(self, dtype):
        T = torch.tensor([-100.0, -1.0, 0.0, T_MAX, T_MAX + 1e-3, 5.0, 100.0, float("inf"), float("nan"),
                          -float("inf")]).to(dtype)
        H = inverse_tonemap(T).float()
        assert torch.isfinite(H).all()
        assert H[:3].tolist() == [0.0, 0.0, 0.0]
        h_max = torch.tensor(H_MAX).to(dtype).float()
        torch.testing.assert_close(H[3:8], h_max.expand(5), rtol=1e-2 if dtype == torch.bfloat16 else 1e-6, atol=0)
        assert H[8] == 0 and H[9] == 0

    @pytest.mark.parametrize("dtype", DTYPES)
    def test_monotone_and_finite(self, dtype):
        T = torch.cat([torch.zeros(1), torch.logspace(-10, 0, 500), torch.linspace(0, 6, 2000)]).sort().values.to(dtype)
        for clamp in (True, False):
            H = inverse_tonemap(T, clamp=clamp)
            assert torch.isfinite(H.float()).all() and (H[1:] >= H[:-1]).all() and (H >= 0).all()

    def test_unclamped_is_larger_but_finite(self):
        H = inverse_tonemap(torch.tensor([5.0, 100.0, float("inf")]), clamp=False)
        assert torch.isfinite(H).all() and (H > H_MAX).all()


class TestDisplayTonemap:
    def test_smoke(self):
        out = display_tonemap(torch.tensor([0.0, 1.0, 1e4]))
        assert float(out[0]) == 0.0 and 0 < float(out[1]) < float(out[2]) <= 1.0

    @pytest.mark.parametrize("shape", [(3,), (3, 32, 128), (2, 3, 64, 128)])
    def test_cardinality(self, shape):
        out = display_tonemap(torch.rand(shape))
        assert out.shape == shape and out.dtype == torch.float32

    @pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16, torch.float64])
    def test_finite_in_unit_range_for_any_input(self, dtype):
        x = torch.tensor([float("nan"), float("inf"), -float("inf"), -5.0, 0.0, 1e-8, 1.0, H_MAX, 1e6, 3e38]
                         ).to(dtype)
        out = display_tonemap(x)
        assert torch.isfinite(out).all() and (out >= 0).all() and (out <= 1).all()
        assert float(out[0]) == 0.0 and float(out[1]) == pytest.approx(1.0, abs=1e-6)

    @pytest.mark.parametrize("exposure", [0.01, 1.0, 100.0])
    def test_monotone(self, exposure):
        """Monotone up to float32 rounding (x / (1 + x) near 1, and the sRGB knee's 3e-8 step) -- far below 1/255."""
        x = _grid(0.0, 1e6).float()
        out = display_tonemap(x, exposure=exposure)
        assert (out[1:] >= out[:-1] - 3e-7).all() and torch.isfinite(out).all()
        assert float(out[-1]) > 0.99 and float(out[0]) == 0.0

    def test_exposure(self):
        x = torch.tensor([0.5])
        torch.testing.assert_close(display_tonemap(x, exposure=2.0), display_tonemap(torch.tensor([1.0])))


class TestSrgb:
    def test_smoke(self):
        torch.testing.assert_close(srgb_encode(torch.tensor([0.0, 1.0])), torch.tensor([0.0, 1.0]))
        torch.testing.assert_close(srgb_decode(torch.tensor([0.0, 1.0])), torch.tensor([0.0, 1.0]))

    @pytest.mark.parametrize("shape", [(3,), (3, 240, 320)])
    def test_cardinality(self, shape):
        assert srgb_encode(torch.rand(shape)).shape == shape and srgb_decode(torch.rand(shape)).shape == shape

    def test_convention_known_values(self):
        """IEC 61966-2-1: linear 0.5 -> 0.7354; sRGB 0.5 -> 0.2140; the pieces meet at 0.0031308 / 0.04045."""
        assert float(srgb_encode(torch.tensor(0.5))) == pytest.approx(0.735357, abs=1e-5)
        assert float(srgb_decode(torch.tensor(0.5))) == pytest.approx(0.214041, abs=1e-5)
        assert float(srgb_encode(torch.tensor(0.0031308))) == pytest.approx(0.04045, abs=1e-5)
        lo, hi = srgb_encode(torch.tensor([0.0031308 - 1e-7, 0.0031308 + 1e-7]))
        assert abs(float(hi - lo)) < 1e-5  # continuous at the knee

    @given(x=st.floats(0.0, 1.0))
    def test_round_trip(self, x):
        t = torch.tensor([x])
        torch.testing.assert_close(srgb_decode(srgb_encode(t)), t, atol=2e-6, rtol=1e-5)
        torch.testing.assert_close(srgb_encode(srgb_decode(t)), t, atol=2e-6, rtol=1e-5)

    def test_monotone_and_clipped(self):
        x = torch.linspace(-1, 2, 3001)
        for f in (srgb_encode, srgb_decode):
            y = f(x)
            assert (y[1:] >= y[:-1] - 1e-7).all() and (y >= 0).all() and (y <= 1).all()  # the knee: a 3e-8 step
        assert float(srgb_encode(torch.tensor(float("nan")))) == 0.0


class TestSampleDistortion:
    def test_smoke(self):
        p = sample_distortion(4, torch.Generator().manual_seed(0))
        assert set(p) == {"exposure", "wb", "gamma"}

    @pytest.mark.parametrize("n", [1, 5, 64])
    def test_cardinality(self, n):
        p = sample_distortion(n, torch.Generator().manual_seed(0))
        assert p["exposure"].shape == (n,) and p["wb"].shape == (n, 3) and p["gamma"].shape == (n,)

    def test_ranges(self):
        p = sample_distortion(5000, torch.Generator().manual_seed(1))
        assert p["exposure"].min() >= 0.1 and p["exposure"].max() <= 10
        assert p["wb"].min() >= 0.8 and p["wb"].max() <= 1.2
        assert p["gamma"].min() >= 0.85 and p["gamma"].max() <= 1.2
        assert 0.9 < float(p["wb"].mean()) < 1.1 and p["exposure"].std() > 0.1

    def test_deterministic(self):
        a = sample_distortion(8, torch.Generator().manual_seed(3))
        b = sample_distortion(8, torch.Generator().manual_seed(3))
        assert all(torch.equal(a[k], b[k]) for k in a)


class TestRadiometricDistortion:
    def _params(self, B, exposure=1.0, wb=(1.0, 1.0, 1.0), gamma=1.0):
        return {"exposure": torch.full((B,), exposure), "wb": torch.tensor([wb] * B), "gamma": torch.full((B,), gamma)}

    def test_smoke(self):
        H = torch.rand(2, 3, 32, 128)
        torch.testing.assert_close(radiometric_distortion(H, self._params(2)), H)

    @pytest.mark.parametrize("shape", [(1, 3), (2, 3, 32, 128), (3, 3, 64, 128)])
    def test_cardinality(self, shape):
        out = radiometric_distortion(torch.rand(shape), sample_distortion(shape[0], torch.Generator().manual_seed(0)))
        assert out.shape == shape and torch.isfinite(out).all()

    def test_convention_formula(self):
        H = torch.rand(2, 3, 4, 5) * 10
        p = self._params(2, exposure=2.0, wb=(0.9, 1.0, 1.1), gamma=1.1)
        want = (H * 2.0 * torch.tensor([0.9, 1.0, 1.1]).view(1, 3, 1, 1)) ** (1 / 1.1)
        torch.testing.assert_close(radiometric_distortion(H, p), want)

    def test_per_image(self):
        H = torch.ones(2, 3, 2, 2)
        p = {"exposure": torch.tensor([1.0, 4.0]), "wb": torch.ones(2, 3), "gamma": torch.tensor([1.0, 2.0])}
        out = radiometric_distortion(H, p)
        torch.testing.assert_close(out[0], torch.ones(3, 2, 2))
        torch.testing.assert_close(out[1], torch.full((3, 2, 2), 2.0))

    def test_zero_and_negative(self):
        out = radiometric_distortion(torch.tensor([[0.0, -1.0, 1.0]]), self._params(1, gamma=0.9))
        assert torch.isfinite(out).all() and out[0, :2].tolist() == [0.0, 0.0]
