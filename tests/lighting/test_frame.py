"""The lighting frame of SPEC §2.1: elaz_to_dir, dir_to_elaz, wrap_azimuth."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from model.lighting.frame import dir_to_elaz, elaz_to_dir, wrap_azimuth

HALF_PI = math.pi / 2

els = st.floats(-HALF_PI, HALF_PI, allow_nan=False)
azs = st.floats(-math.pi, math.pi, allow_nan=False)
any_az = st.floats(-50.0, 50.0, allow_nan=False)


def _angle_diff(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """|a - b| modulo 2pi, in [0, pi]."""
    d = torch.remainder(a - b, 2 * math.pi)
    return torch.minimum(d, 2 * math.pi - d)


class TestElazToDir:
    def test_smoke(self):
        d = elaz_to_dir(torch.tensor(0.0), torch.tensor(0.0))
        torch.testing.assert_close(d, torch.tensor([0.0, 1.0, 0.0]))

    @pytest.mark.parametrize("shape", [(), (1,), (5,), (2, 3), (2, 3, 4)])
    def test_cardinality(self, shape):
        el, az = torch.rand(shape), torch.rand(shape)
        assert elaz_to_dir(el, az).shape == (*shape, 3)

    def test_broadcast(self):
        assert elaz_to_dir(torch.zeros(4, 1), torch.zeros(1, 7)).shape == (4, 7, 3)

    def test_exception(self):
        with pytest.raises(RuntimeError):
            elaz_to_dir(torch.zeros(3), torch.zeros(4))

    def test_convention_axes(self):
        """az = 0 ahead (+y), az = +90 deg camera right (+x), az = 180 behind (-y), el = +90 zenith (+z)."""
        cases = {(0.0, 0.0): (0, 1, 0), (0.0, HALF_PI): (1, 0, 0), (0.0, -HALF_PI): (-1, 0, 0),
                 (0.0, math.pi): (0, -1, 0), (HALF_PI, 0.3): (0, 0, 1), (-HALF_PI, -2.0): (0, 0, -1)}
        for (el, az), want in cases.items():
            got = elaz_to_dir(torch.tensor(el, dtype=torch.float64), torch.tensor(az, dtype=torch.float64))
            torch.testing.assert_close(got, torch.tensor(want, dtype=torch.float64), atol=1e-12, rtol=0)

    def test_convention_formula(self):
        el, az = torch.tensor(0.4, dtype=torch.float64), torch.tensor(-2.1, dtype=torch.float64)
        want = torch.stack([el.cos() * az.sin(), el.cos() * az.cos(), el.sin()])
        torch.testing.assert_close(elaz_to_dir(el, az), want)

    def test_convention_right_handed(self):
        """x (right) cross y (forward) = z (up)."""
        x = elaz_to_dir(torch.tensor(0.0), torch.tensor(HALF_PI))
        y = elaz_to_dir(torch.tensor(0.0), torch.tensor(0.0))
        z = elaz_to_dir(torch.tensor(HALF_PI), torch.tensor(0.0))
        torch.testing.assert_close(torch.linalg.cross(x, y), z, atol=1e-6, rtol=0)

    @given(el=els, az=any_az)
    def test_unit_length(self, el, az):
        d = elaz_to_dir(torch.tensor(el, dtype=torch.float64), torch.tensor(az, dtype=torch.float64))
        assert abs(float(d.norm()) - 1.0) < 1e-12

    @given(el=els, az=azs, k=st.integers(-5, 5))
    def test_periodic_in_azimuth(self, el, az, k):
        el_t = torch.tensor(el, dtype=torch.float64)
        a = elaz_to_dir(el_t, torch.tensor(az, dtype=torch.float64))
        b = elaz_to_dir(el_t, torch.tensor(az + 2 * math.pi * k, dtype=torch.float64))
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)

    def test_gradcheck(self):
        el = torch.rand(4, dtype=torch.float64, requires_grad=True)
        az = torch.rand(4, dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(elaz_to_dir, (el, az))


class TestDirToElaz:
    def test_smoke(self):
        el, az = dir_to_elaz(torch.tensor([1.0, 0.0, 0.0]))
        assert float(el) == 0.0 and float(az) == pytest.approx(HALF_PI)

    @pytest.mark.parametrize("shape", [(), (1,), (5,), (2, 3)])
    def test_cardinality(self, shape):
        el, az = dir_to_elaz(torch.randn(*shape, 3))
        assert el.shape == shape and az.shape == shape

    @pytest.mark.parametrize("shape", [(3, 2), (4,), (2, 4)])
    def test_exception(self, shape):
        with pytest.raises(ValueError, match="3"):
            dir_to_elaz(torch.zeros(shape))

    @given(el=els, az=azs)
    def test_round_trip_float64(self, el, az):
        el_t, az_t = torch.tensor(el, dtype=torch.float64), torch.tensor(az, dtype=torch.float64)
        el2, az2 = dir_to_elaz(elaz_to_dir(el_t, az_t))
        assert abs(float(el2 - el_t)) < 1e-7
        if abs(el) < HALF_PI - 1e-6:  # azimuth is undefined at the poles
            assert float(_angle_diff(az2, az_t)) < 1e-6
        assert -math.pi < float(az2) <= math.pi

    @given(x=st.floats(-1e3, 1e3), y=st.floats(-1e3, 1e3), z=st.floats(-1e3, 1e3))
    def test_round_trip_direction_float32(self, x, y, z):
        """elaz_to_dir(dir_to_elaz(d)) = d / |d| (well-conditioned everywhere, poles included)."""
        d = torch.tensor([x, y, z], dtype=torch.float32)
        if float(d.norm()) < 1e-3:
            return
        back = elaz_to_dir(*dir_to_elaz(d))
        torch.testing.assert_close(back, d / d.norm(), atol=2e-6, rtol=0)

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_poles(self, dtype):
        el, az = dir_to_elaz(torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.0, 0.0, 5.0]], dtype=dtype))
        torch.testing.assert_close(el, torch.tensor([HALF_PI, -HALF_PI, HALF_PI], dtype=dtype))
        assert torch.isfinite(az).all() and (az == 0).all()  # documented: az = 0 at the exact poles

    @pytest.mark.parametrize("eps", [1e-2, 1e-3, 3e-4, 1e-5])
    def test_near_poles_float32_precision(self, eps):
        """A direction eps rad from the zenith keeps its elevation in float32 (asin(z/|d|) would snap to 90 deg)."""
        d = torch.tensor([[math.sin(eps), 0.0, math.cos(eps)], [0.0, -math.sin(eps), -math.cos(eps)]])
        el, az = dir_to_elaz(d)
        torch.testing.assert_close(el, torch.tensor([HALF_PI - eps, -(HALF_PI - eps)]), atol=1e-7, rtol=0)
        torch.testing.assert_close(az, torch.tensor([HALF_PI, math.pi]), atol=1e-6, rtol=0)

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_near_poles_stay_finite(self, dtype):
        d = elaz_to_dir(torch.tensor([HALF_PI, -HALF_PI, HALF_PI - 1e-7], dtype=dtype), torch.tensor([1.0, -2.0, 3.0],
                                                                                                      dtype=dtype))
        el, az = dir_to_elaz(d)
        assert torch.isfinite(el).all() and torch.isfinite(az).all()
        assert (el.abs() <= HALF_PI + 1e-6).all()

    def test_not_normalised(self):
        el, az = dir_to_elaz(torch.tensor([0.0, 10.0, 10.0]))
        assert float(el) == pytest.approx(math.pi / 4) and float(az) == 0.0

    def test_convention_az_range_behind(self):
        """Straight behind is +180 deg, never -180 (reported az in (-180, 180])."""
        for d in ([0.0, -1.0, 0.0], [-0.0, -1.0, 0.0], [0.0, -1.0, 0.5]):
            _, az = dir_to_elaz(torch.tensor(d, dtype=torch.float64))
            assert float(az) == pytest.approx(math.pi, abs=1e-12), d

    def test_convention_right_is_positive(self):
        _, az = dir_to_elaz(torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 1.0, 0.0]]))
        torch.testing.assert_close(az, torch.tensor([HALF_PI, -HALF_PI, math.pi / 4]))

    @given(el=els)
    def test_plus_minus_180_same_direction(self, el):
        el_t = torch.tensor(el, dtype=torch.float64)
        a = elaz_to_dir(el_t, torch.tensor(math.pi, dtype=torch.float64))
        b = elaz_to_dir(el_t, torch.tensor(-math.pi, dtype=torch.float64))
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
        if abs(el) < HALF_PI - 1e-6:
            _, az = dir_to_elaz(a)
            assert float(az) == pytest.approx(math.pi, abs=1e-9)


class TestWrapAzimuth:
    def test_smoke(self):
        out = wrap_azimuth(torch.tensor([-math.pi, 3 * HALF_PI], dtype=torch.float64))
        torch.testing.assert_close(out, torch.tensor([math.pi, -HALF_PI], dtype=torch.float64))

    @pytest.mark.parametrize("shape", [(), (3,), (2, 5)])
    def test_cardinality(self, shape):
        assert wrap_azimuth(torch.zeros(shape)).shape == shape

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_convention_plus_minus_180(self, dtype):
        """-180 and +180 are the same azimuth and both report as +180; the range is (-180, 180]."""
        out = wrap_azimuth(torch.tensor([-math.pi, math.pi], dtype=dtype))
        torch.testing.assert_close(out, torch.full((2,), math.pi, dtype=dtype))
        # odd multiples of pi: exact in float64; in float32 the rounded input may land just above -pi (same angle)
        far = wrap_azimuth(torch.tensor([3 * math.pi, -3 * math.pi, 101 * math.pi], dtype=dtype))
        assert ((far > -math.pi) & (far <= math.pi + 1e-6)).all()
        want = torch.tensor([3 * math.pi, -3 * math.pi, 101 * math.pi], dtype=dtype).double()  # rounded inputs
        assert (_angle_diff(far.double(), want) < 1e-6).all()
        if dtype == torch.float64:
            torch.testing.assert_close(far, torch.full((3,), math.pi, dtype=dtype))

    @given(az=st.floats(-1e3, 1e3, allow_nan=False))
    def test_range_and_equivalence(self, az):
        a = torch.tensor(az, dtype=torch.float64)
        w = wrap_azimuth(a)
        assert -math.pi < float(w) <= math.pi
        assert float(_angle_diff(w, a)) < 1e-9

    @given(az=st.floats(-math.pi, math.pi, allow_nan=False, exclude_min=True))
    def test_identity_inside_range(self, az):
        assert float(wrap_azimuth(torch.tensor(az, dtype=torch.float64))) == pytest.approx(az, abs=1e-12)

    @given(az=st.floats(-20.0, 20.0, allow_nan=False))
    def test_float32_range(self, az):
        w = wrap_azimuth(torch.tensor(az, dtype=torch.float32))
        assert -math.pi < float(w) <= math.pi + 1e-6

    def test_idempotent(self):
        a = torch.linspace(-30, 30, 1001, dtype=torch.float64)
        torch.testing.assert_close(wrap_azimuth(wrap_azimuth(a)), wrap_azimuth(a))
