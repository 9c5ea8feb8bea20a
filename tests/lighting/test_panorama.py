"""Equirectangular grids of SPEC §2.2: pixel_elaz, pano_directions, solid_angle, dir_to_pixel, roll_azimuth."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from model.lighting.frame import dir_to_elaz, elaz_to_dir
from model.lighting.panorama import DOME_H, PANO_H, PANO_W, dir_to_pixel, pano_directions, pixel_elaz, roll_azimuth, \
    solid_angle
from model.lighting.sun import cos_mask, sun_mask

HEIGHTS = [PANO_H, DOME_H]
COL_DEG = 360.0 / PANO_W  # 2.8125
ROW_DEG = 180.0 / PANO_H  # 2.8125


def _rot_z(d: torch.Tensor, angle: float) -> torch.Tensor:
    """Rotate directions about +z so that azimuth (measured from +y toward +x) grows by ``angle``."""
    c, s = math.cos(angle), math.sin(angle)
    x, y, z = d.unbind(-1)
    return torch.stack([x * c + y * s, -x * s + y * c, z], dim=-1)


class TestConstants:
    def test_convention_sizes(self):
        assert (PANO_W, PANO_H, DOME_H) == (128, 64, 32)


class TestPixelElaz:
    @pytest.mark.parametrize("height", HEIGHTS)
    def test_smoke(self, height):
        el, az = pixel_elaz(height)
        assert torch.isfinite(el).all() and torch.isfinite(az).all()

    @pytest.mark.parametrize("height", HEIGHTS)
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_cardinality(self, height, dtype):
        el, az = pixel_elaz(height, dtype=dtype)
        assert el.shape == az.shape == (height, PANO_W)
        assert el.dtype == az.dtype == dtype

    @pytest.mark.parametrize("height", [0, 1, 16, 33, 63, 65, 128])
    def test_exception(self, height):
        with pytest.raises(ValueError, match="height"):
            pixel_elaz(height)

    def test_convention_formula(self):
        el, az = pixel_elaz(PANO_H, dtype=torch.float64)
        r, c = torch.meshgrid(torch.arange(64.0, dtype=torch.float64), torch.arange(128.0, dtype=torch.float64),
                              indexing="ij")
        torch.testing.assert_close(torch.rad2deg(az), (c + 0.5) / 128 * 360 - 180)
        torch.testing.assert_close(torch.rad2deg(el), 90 - (r + 0.5) / 64 * 180)

    def test_convention_row0_is_top(self):
        el, _ = pixel_elaz(PANO_H, dtype=torch.float64)
        assert math.degrees(el[0, 0]) == pytest.approx(88.59375, abs=1e-9)
        assert math.degrees(el[63, 0]) == pytest.approx(-88.59375, abs=1e-9)
        assert (el[1:, 0] < el[:-1, 0]).all()  # rows go down

    def test_convention_column0(self):
        _, az = pixel_elaz(PANO_H, dtype=torch.float64)
        assert math.degrees(az[0, 0]) == pytest.approx(-178.59375, abs=1e-9)
        assert math.degrees(az[0, 127]) == pytest.approx(178.59375, abs=1e-9)
        assert (az[0, 1:] > az[0, :-1]).all()  # azimuth grows to the right, toward the camera's right (+x)

    def test_convention_centre_is_forward(self):
        """Camera-forward (az = 0) is the centre of the image: the seam between columns 63 and 64."""
        _, az = pixel_elaz(PANO_H, dtype=torch.float64)
        assert math.degrees(az[0, 63]) == pytest.approx(-COL_DEG / 2) and math.degrees(az[0, 64]) == pytest.approx(
            COL_DEG / 2)

    def test_convention_dome_is_upper_rows(self):
        el64, az64 = pixel_elaz(PANO_H)
        el32, az32 = pixel_elaz(DOME_H)
        torch.testing.assert_close(el32, el64[:32], rtol=0, atol=0)
        torch.testing.assert_close(az32, az64[:32], rtol=0, atol=0)
        assert (el32 > 0).all() and (el64[32:] < 0).all()


class TestPanoDirections:
    @pytest.mark.parametrize("height", HEIGHTS)
    def test_cardinality(self, height):
        d = pano_directions(height)
        assert d.shape == (height, PANO_W, 3) and d.dtype == torch.float32
        assert pano_directions(height, dtype=torch.float64).dtype == torch.float64

    def test_exception(self):
        with pytest.raises(ValueError):
            pano_directions(40)

    @pytest.mark.parametrize("height", HEIGHTS)
    def test_unit_and_consistent(self, height):
        d = pano_directions(height, dtype=torch.float64)
        torch.testing.assert_close(d.norm(dim=-1), torch.ones(height, PANO_W, dtype=torch.float64))
        torch.testing.assert_close(d, elaz_to_dir(*pixel_elaz(height, dtype=torch.float64)))

    def test_convention_axes(self):
        """Forward (+y) between columns 63/64, right (+x) between 95/96, behind (-y) at the seam, up at row 0."""
        d = pano_directions(PANO_H, dtype=torch.float64)
        fwd = (d[31, 63] + d[31, 64] + d[32, 63] + d[32, 64]) / 4
        right = (d[31, 95] + d[31, 96] + d[32, 95] + d[32, 96]) / 4
        back = (d[31, 0] + d[31, 127] + d[32, 0] + d[32, 127]) / 4
        for v, want in ((fwd, [0, 1, 0]), (right, [1, 0, 0]), (back, [0, -1, 0])):
            torch.testing.assert_close(v / v.norm(), torch.tensor(want, dtype=torch.float64), atol=1e-12, rtol=0)
        assert (d[0, :, 2] > 0.999).all() and (d[63, :, 2] < -0.999).all()


class TestSolidAngle:
    @pytest.mark.parametrize("height", HEIGHTS)
    def test_cardinality(self, height):
        om = solid_angle(height)
        assert om.shape == (height, PANO_W) and om.dtype == torch.float32

    def test_exception(self):
        with pytest.raises(ValueError):
            solid_angle(100)

    @pytest.mark.parametrize(("height", "total"), [(PANO_H, 4 * math.pi), (DOME_H, 2 * math.pi)])
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_sum(self, height, total, dtype):
        om = solid_angle(height, dtype=dtype)
        assert float(om.double().sum()) == pytest.approx(total, rel=1e-6)

    def test_convention_formula(self):
        om = solid_angle(PANO_H, dtype=torch.float64)
        r = torch.arange(64, dtype=torch.float64)
        top = torch.deg2rad(90 - r * 180 / 64)
        bottom = top - math.pi / 64
        want = (2 * math.pi / 128) * (torch.sin(top) - torch.sin(bottom))
        torch.testing.assert_close(om, want[:, None].expand(64, 128))

    def test_convention_dome_is_upper_rows(self):
        torch.testing.assert_close(solid_angle(DOME_H), solid_angle(PANO_H)[:32], rtol=0, atol=0)

    def test_symmetry_and_positivity(self):
        om = solid_angle(PANO_H, dtype=torch.float64)
        assert (om > 0).all()
        torch.testing.assert_close(om, om.flip(0))
        col = om[:, 0]
        assert (col[1:32] > col[:31]).all()  # largest at the horizon, smallest at the poles
        assert float(col[31] / col[0]) > 40

    def test_matches_monte_carlo_cap(self):
        """Row 0 is the polar cap of half-angle 2.8125 deg: 2pi(1 - cos) / 128 per pixel."""
        om = solid_angle(PANO_H, dtype=torch.float64)
        cap = 2 * math.pi * (1 - math.cos(math.radians(ROW_DEG))) / 128
        assert float(om[0, 0]) == pytest.approx(cap, rel=1e-12)


class TestDirToPixel:
    @pytest.mark.parametrize("height", HEIGHTS)
    def test_smoke(self, height):
        row, col = dir_to_pixel(torch.tensor([0.0, 1.0, 0.5]), height)
        assert row.dtype == col.dtype == torch.int64
        assert (int(row), int(col)) == (int(math.floor((90 - math.degrees(math.atan(0.5))) / ROW_DEG)), 64)

    @pytest.mark.parametrize("shape", [(), (1,), (7,), (2, 3)])
    def test_cardinality(self, shape):
        row, col = dir_to_pixel(torch.randn(*shape, 3))
        assert row.shape == col.shape == shape

    def test_exception(self):
        with pytest.raises(ValueError):
            dir_to_pixel(torch.randn(4, 3), 48)
        with pytest.raises(ValueError):
            dir_to_pixel(torch.randn(4, 2))

    @pytest.mark.parametrize("height", HEIGHTS)
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_pixel_centre_identity(self, height, dtype):
        """pixel centre -> direction -> pixel is the identity, for every pixel of 128x64 and 128x32."""
        row, col = dir_to_pixel(pano_directions(height, dtype=dtype), height)
        r, c = torch.meshgrid(torch.arange(height), torch.arange(PANO_W), indexing="ij")
        assert torch.equal(row, r) and torch.equal(col, c)

    @given(el=st.floats(-math.pi / 2, math.pi / 2), az=st.floats(-math.pi, math.pi))
    def test_direction_inside_its_pixel(self, el, az):
        d = elaz_to_dir(torch.tensor(el, dtype=torch.float64), torch.tensor(az, dtype=torch.float64))
        row, col = dir_to_pixel(d, PANO_H)
        el2, az2 = dir_to_elaz(d)
        el_deg, az_deg = math.degrees(float(el2)), math.degrees(float(az2))
        top = 90 - int(row) * ROW_DEG
        left = int(col) * COL_DEG - 180
        assert top - ROW_DEG - 1e-9 <= el_deg <= top + 1e-9
        # az in [left, left + 2.8125), with +180 on the seam belonging to column 0 ([-180, -177.1875))
        off = (az_deg - left) % 360
        assert off < COL_DEG + 1e-9 or off > 360 - 1e-9

    @given(el=st.floats(-math.pi / 2, 0.0), az=st.floats(-math.pi, math.pi))
    def test_dome_clips_below_horizon(self, el, az):
        d = elaz_to_dir(torch.tensor(el, dtype=torch.float64), torch.tensor(az, dtype=torch.float64))
        row, col = dir_to_pixel(d, DOME_H)
        row64, col64 = dir_to_pixel(d, PANO_H)
        assert int(row) == 31 and int(col) == int(col64)

    @given(r=st.integers(0, 63), c=st.integers(0, 127), u=st.floats(0.02, 0.98), v=st.floats(0.02, 0.98))
    def test_any_point_inside_pixel(self, r, c, u, v):
        el = math.radians(90 - (r + u) * ROW_DEG)
        az = math.radians((c + v) * COL_DEG - 180)
        row, col = dir_to_pixel(elaz_to_dir(torch.tensor(el), torch.tensor(az)), PANO_H)
        assert (int(row), int(col)) == (r, c)

    def test_convention_wrap(self):
        """az = +-180 deg is the same direction; it lands on the seam column (0 or 127), never elsewhere."""
        els = torch.tensor([0.3, 0.3, 1.2, -0.4], dtype=torch.float64)
        azs = torch.tensor([math.pi, -math.pi, math.pi, -math.pi], dtype=torch.float64)
        for dtype in (torch.float32, torch.float64):
            _, col = dir_to_pixel(elaz_to_dir(els, azs).to(dtype))
            assert set(col.tolist()) <= {0, 127}
        _, col = dir_to_pixel(torch.tensor([0.0, -1.0, 0.2]))
        assert int(col) == 0  # exactly behind: half-open columns put the seam in column 0
        _, col = dir_to_pixel(elaz_to_dir(torch.tensor(0.0), torch.tensor(math.radians(179.0))))
        assert int(col) == 127
        _, col = dir_to_pixel(elaz_to_dir(torch.tensor(0.0), torch.tensor(math.radians(-179.0))))
        assert int(col) == 0

    def test_convention_axes(self):
        row, col = dir_to_pixel(torch.tensor([[0.0, 1.0, 1e-3], [1.0, 0.0, 1e-3], [-1.0, 0.0, 1e-3], [0.0, 0, 1],
                                              [0.0, 0, -1]]))
        assert col.tolist()[:3] == [64, 96, 32]
        assert row.tolist() == [31, 31, 31, 0, 63]


class TestRollAzimuth:
    def test_smoke(self):
        x = torch.arange(128.0)
        torch.testing.assert_close(roll_azimuth(x, 1)[:3], torch.tensor([127.0, 0.0, 1.0]))

    @pytest.mark.parametrize("shape", [(128,), (3, 128), (2, 3, 32, 128), (5, 1, 64, 128)])
    def test_cardinality(self, shape):
        assert roll_azimuth(torch.randn(shape), 5).shape == shape

    @pytest.mark.parametrize("shape", [(127,), (3, 64), (2, 3, 128, 64)])
    def test_exception(self, shape):
        with pytest.raises(ValueError, match="128"):
            roll_azimuth(torch.randn(shape), 1)

    @given(k=st.integers(-400, 400), c=st.integers(0, 127), r=st.integers(0, 63))
    def test_convention_azimuth_grows(self, k, c, r):
        """A bright pixel at column c moves to column (c + k) mod 128: its azimuth grows by k * 360/128 deg."""
        x = torch.zeros(1, 64, 128)
        x[0, r, c] = 1.0
        y = roll_azimuth(x, k)
        assert int(y.flatten().argmax()) == r * 128 + (c + k) % 128
        _, az = pixel_elaz(PANO_H, dtype=torch.float64)
        grown = math.degrees(float(az[r, (c + k) % 128] - az[r, c]))
        assert ((grown - k * COL_DEG + 180) % 360) - 180 == pytest.approx(0.0, abs=1e-9)

    @given(k=st.integers(-300, 300))
    def test_inverse_and_period(self, k):
        x = torch.randn(2, 3, 32, 128)
        assert torch.equal(roll_azimuth(roll_azimuth(x, k), -k), x)
        assert torch.equal(roll_azimuth(x, k + 128), roll_azimuth(x, k))
        assert torch.equal(roll_azimuth(x, 128), x)

    @given(el=st.floats(0.05, 1.5), az=st.floats(-math.pi, math.pi), k=st.integers(-130, 130))
    def test_matches_rotating_the_sun(self, el, az, k):
        """Rolling M_sun / M_cos by k columns equals the masks of the sun rotated by k * 2.8125 deg in azimuth."""
        row, col = dir_to_pixel(elaz_to_dir(torch.tensor(el, dtype=torch.float64),
                                            torch.tensor(az, dtype=torch.float64)), PANO_H)
        centres = pano_directions(PANO_H, dtype=torch.float64)
        s = centres[row, col][None]  # a pixel-centre sun, so the rotated sun is a pixel centre too
        s_rot = _rot_z(s, math.radians(k * COL_DEG))
        assert torch.equal(roll_azimuth(sun_mask(s.float()), k), sun_mask(s_rot.float()))
        torch.testing.assert_close(roll_azimuth(cos_mask(s), k), cos_mask(s_rot), atol=1e-9, rtol=0)
