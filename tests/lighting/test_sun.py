"""Sun position of SPEC §2.3: the 8x32 grid + no-sun class, M_sun, M_cos, sub-cell refinement, the sun splat."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import assume, given
from hypothesis import strategies as st

from model.lighting.frame import dir_to_elaz, elaz_to_dir
from model.lighting.panorama import DOME_H, PANO_H, PANO_W, dir_to_pixel, pano_directions, pixel_elaz, solid_angle
from model.lighting.sun import N_CELLS, N_CLASSES, NO_SUN, SUN_COLS, SUN_ROWS, cell_to_elaz, cos_mask, elaz_to_cell, \
    mean_sun_direction, mirror_sun_probs, refine_sun, splat_sun, sun_class, sun_mask, top_k_cells

CELL_DEG = 11.25
HALF_CELL_DEG = 5.625
dome_el = st.floats(0.0, math.pi / 2)
full_el = st.floats(-math.pi / 2, math.pi / 2)
azs = st.floats(-math.pi, math.pi)


def _wrapdeg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _dir(el_deg: float, az_deg: float, dtype=torch.float32) -> torch.Tensor:
    return elaz_to_dir(torch.tensor(math.radians(el_deg), dtype=torch.float64),
                       torch.tensor(math.radians(az_deg), dtype=torch.float64)).to(dtype)


def _pixel_centre_dir(row: int, col: int) -> torch.Tensor:
    """(1, 3) float32 direction of the centre of local-grid pixel (row, col)."""
    return pano_directions(PANO_H, dtype=torch.float64)[row, col][None].float()


def _one_hot(idx: list[int]) -> torch.Tensor:
    p = torch.zeros(len(idx), N_CLASSES)
    p[torch.arange(len(idx)), torch.tensor(idx)] = 1.0
    return p


class TestConstants:
    def test_convention(self):
        assert (SUN_ROWS, SUN_COLS, N_CELLS, NO_SUN, N_CLASSES) == (8, 32, 256, 256, 257)


class TestCellToElaz:
    def test_smoke(self):
        el, az = cell_to_elaz(torch.tensor([0, 255]))
        torch.testing.assert_close(torch.rad2deg(el), torch.tensor([84.375, 5.625]))
        torch.testing.assert_close(torch.rad2deg(az), torch.tensor([-174.375, 174.375]))

    @pytest.mark.parametrize("shape", [(), (1,), (5,), (2, 3)])
    def test_cardinality(self, shape):
        el, az = cell_to_elaz(torch.randint(0, 256, shape))
        assert el.shape == az.shape == shape

    def test_convention_index(self):
        """Class index 32*i + j: i = elevation band (0 at the zenith), j = azimuth band (0 from az = -180 deg)."""
        i, j = torch.meshgrid(torch.arange(8), torch.arange(32), indexing="ij")
        el, az = cell_to_elaz((32 * i + j).flatten())
        torch.testing.assert_close(torch.rad2deg(el).double(), (90 - (i.flatten() + 0.5) * CELL_DEG).double(),
                                   atol=1e-5, rtol=0)
        torch.testing.assert_close(torch.rad2deg(az).double(), ((j.flatten() + 0.5) * CELL_DEG - 180).double(),
                                   atol=1e-5, rtol=0)

    def test_round_trip_all_cells(self):
        k = torch.arange(N_CELLS)
        assert torch.equal(elaz_to_cell(*cell_to_elaz(k)), k)


class TestElazToCell:
    def test_smoke(self):
        assert int(elaz_to_cell(torch.tensor(math.radians(84.0)), torch.tensor(math.radians(-179.0)))) == 0

    @pytest.mark.parametrize("shape", [(), (4,), (2, 3)])
    def test_cardinality(self, shape):
        c = elaz_to_cell(torch.rand(shape), torch.rand(shape))
        assert c.shape == shape and c.dtype == torch.int64

    def test_exception(self):
        with pytest.raises(RuntimeError):
            elaz_to_cell(torch.zeros(3), torch.zeros(4))

    @given(el=dome_el, az=azs)
    def test_within_half_cell(self, el, az):
        """The cell containing (el, az) has its centre within 5.625 deg in elevation and (wrapped) azimuth."""
        k = elaz_to_cell(torch.tensor(el), torch.tensor(az))
        assert 0 <= int(k) < N_CELLS
        cel, caz = cell_to_elaz(k)
        assert abs(math.degrees(float(cel) - el)) <= HALF_CELL_DEG + 1e-4
        assert abs(_wrapdeg(math.degrees(float(caz) - az))) <= HALF_CELL_DEG + 1e-4

    def test_convention_cells_cover_dome_pixels(self):
        """Cell (i, j) covers dome rows 4i..4i+3 and columns 4j..4j+3."""
        el, az = pixel_elaz(DOME_H, dtype=torch.float64)
        r, c = torch.meshgrid(torch.arange(DOME_H), torch.arange(PANO_W), indexing="ij")
        assert torch.equal(elaz_to_cell(el, az), 32 * (r // 4) + c // 4)

    @given(el=dome_el, az=azs, k=st.integers(-3, 3))
    def test_azimuth_wraps(self, el, az, k):
        a = elaz_to_cell(torch.tensor(el, dtype=torch.float64), torch.tensor(az, dtype=torch.float64))
        b = elaz_to_cell(torch.tensor(el, dtype=torch.float64), torch.tensor(az + 2 * math.pi * k, dtype=torch.float64))
        off = (az + math.pi) / math.radians(CELL_DEG)
        assume(abs(off - round(off)) > 1e-6)  # not on a cell boundary, where rounding may pick either side
        assert int(a) == int(b)

    def test_convention_seam(self):
        """az = +-180 deg both belong to azimuth band 0 or 31 of the same elevation band."""
        k = elaz_to_cell(torch.tensor([0.3, 0.3]), torch.tensor([math.pi, -math.pi]))
        assert set((k % 32).tolist()) <= {0, 31} and set((k // 32).tolist()) == {6}

    @given(el=st.floats(-math.pi / 2, 0.0), az=azs)
    def test_below_horizon_clips_to_last_band(self, el, az):
        assert int(elaz_to_cell(torch.tensor(el), torch.tensor(az))) // 32 == 7

    def test_zenith(self):
        assert int(elaz_to_cell(torch.tensor(math.pi / 2), torch.tensor(0.3))) // 32 == 0


class TestSunClass:
    def test_smoke(self):
        cls = sun_class(_dir(84.0, -179.0)[None])
        assert cls.tolist() == [0]

    @pytest.mark.parametrize("B", [1, 2, 5])
    def test_cardinality(self, B):
        assert sun_class(torch.randn(B, 3)).shape == (B,)

    def test_convention_no_sun(self):
        d = torch.stack([_dir(30.0, 10.0), _dir(30.0, 10.0), _dir(-5.0, 10.0), _dir(60.0, -100.0)])
        cls = sun_class(d, torch.tensor([True, False, True, True]))
        want = int(elaz_to_cell(torch.tensor(math.radians(30.0)), torch.tensor(math.radians(10.0))))
        assert cls.tolist()[:3] == [want, NO_SUN, NO_SUN]
        assert 0 <= cls.tolist()[3] < N_CELLS
        assert sun_class(d).tolist()[2] == NO_SUN  # below the horizon even without a sunny flag


class TestSunMask:
    def test_smoke(self):
        m = sun_mask(_dir(45.0, 20.0)[None])
        assert float(m.sum()) == 64

    @pytest.mark.parametrize("B", [1, 2, 4])
    @pytest.mark.parametrize("height", [DOME_H, PANO_H])
    def test_cardinality(self, B, height):
        m = sun_mask(torch.randn(B, 3).abs() + 0.1, height=height)
        assert m.shape == (B, 1, height, PANO_W) and m.dtype == torch.float32

    def test_exception(self):
        with pytest.raises((RuntimeError, ValueError, IndexError)):
            sun_mask(torch.randn(2, 2))

    @given(r=st.integers(4, 27), c=st.integers(0, 127))
    def test_patch_8x8(self, r, c):
        """Away from the zenith and the horizon: exactly 64 ones, rows [r-4, r+4), columns [c-4, c+4) wrapped."""
        m = sun_mask(_pixel_centre_dir(r, c))[0, 0]
        assert set(m.unique().tolist()) <= {0.0, 1.0}
        assert float(m.sum()) == 64
        rows = torch.arange(r - 4, r + 4)
        cols = torch.arange(c - 4, c + 4) % PANO_W
        assert (m[rows][:, cols] == 1).all()
        assert m[r, c] == 1

    @pytest.mark.parametrize(("r", "n_rows"), [(0, 4), (1, 5), (2, 6), (3, 7), (4, 8)])
    def test_convention_clipped_at_zenith(self, r, n_rows):
        m = sun_mask(_pixel_centre_dir(r, 50))[0, 0]
        assert float(m.sum()) == 8 * n_rows
        assert m.sum(1).nonzero().flatten().tolist() == list(range(0, r + 4))

    @pytest.mark.parametrize(("r", "n_rows"), [(27, 8), (28, 8), (29, 7), (30, 6), (31, 5)])
    def test_convention_clipped_at_horizon(self, r, n_rows):
        """The dome mask is clipped at row 31; the same patch in a 64-row mask is not."""
        m = sun_mask(_pixel_centre_dir(r, 50))[0, 0]
        assert float(m.sum()) == 8 * n_rows
        m64 = sun_mask(_pixel_centre_dir(r, 50), height=PANO_H)[0, 0]
        assert float(m64.sum()) == 64
        torch.testing.assert_close(m64[:32], m, rtol=0, atol=0)

    @pytest.mark.parametrize(("c", "cols"), [(0, [124, 125, 126, 127, 0, 1, 2, 3]),
                                             (127, [123, 124, 125, 126, 127, 0, 1, 2]),
                                             (2, [126, 127, 0, 1, 2, 3, 4, 5]),
                                             (125, [121, 122, 123, 124, 125, 126, 127, 0])])
    def test_convention_wraps_in_azimuth(self, c, cols):
        m = sun_mask(_pixel_centre_dir(15, c))[0, 0]
        assert sorted(m.sum(0).nonzero().flatten().tolist()) == sorted(cols)
        assert float(m.sum()) == 64

    def test_convention_wrap_at_plus_minus_180(self):
        """A sun just either side of az = 180 deg gives a patch straddling the seam: columns 124..127 and 0..3."""
        for az in (179.9, -179.9):
            m = sun_mask(_dir(40.0, az)[None])[0, 0]
            got = set(m.sum(0).nonzero().flatten().tolist())
            assert got in ({124, 125, 126, 127, 0, 1, 2, 3}, {123, 124, 125, 126, 127, 0, 1, 2}), (az, got)
            assert float(m.sum()) == 64

    def test_convention_empty_when_not_present(self):
        d = torch.stack([_dir(40.0, 10.0), _dir(40.0, 10.0), _dir(80.0, -170.0)])
        m = sun_mask(d, present=torch.tensor([True, False, False]))
        assert float(m[0].sum()) == 64 and float(m[1:].abs().sum()) == 0

    def test_centred_on_sun_pixel(self):
        d = _dir(33.3, -61.7)[None]
        fy, fx = dir_to_pixel(d, DOME_H)
        m = sun_mask(d)[0, 0]
        rows = m.sum(1).nonzero().flatten()
        cols = m.sum(0).nonzero().flatten()
        assert rows.tolist() == list(range(int(fy) - 4, int(fy) + 4))
        assert cols.tolist() == list(range(int(fx) - 4, int(fx) + 4))

    def test_batch_independent(self):
        d = torch.stack([_dir(40.0, 10.0), _dir(70.0, -150.0)])
        m = sun_mask(d)
        assert torch.equal(m[1:], sun_mask(d[1:]))
        assert not torch.equal(m[0], m[1])


class TestCosMask:
    def test_smoke(self):
        m = cos_mask(_dir(30.0, 0.0)[None])
        assert torch.isfinite(m).all()

    @pytest.mark.parametrize("B", [1, 2, 5])
    def test_cardinality(self, B):
        assert cos_mask(torch.randn(B, 3)).shape == (B, 1, PANO_H, PANO_W)

    @given(el=full_el, az=azs)
    def test_range_and_peak_opposite(self, el, az):
        s = elaz_to_dir(torch.tensor(el, dtype=torch.float64), torch.tensor(az, dtype=torch.float64))[None]
        m = cos_mask(s)[0, 0]
        assert float(m.min()) >= 0.0 and float(m.max()) <= 1.0
        pr, pc = dir_to_pixel(-s[0], PANO_H)
        assert float(m[pr, pc]) == pytest.approx(float(m.max()), abs=2e-3)
        assert float(m.max()) > math.cos(math.radians(2.8125))  # within a pixel diagonal of -s
        sr, sc = dir_to_pixel(s[0], PANO_H)
        assert float(m[sr, sc]) == 0.0  # facing the sun's side: no light reaches a surface with normal along -d

    def test_convention_formula(self):
        s = torch.tensor([[0.3, -0.5, 0.8]], dtype=torch.float64)
        s_unit = s / s.norm()
        d = pano_directions(PANO_H, dtype=torch.float64)
        want = (-(d * s_unit[0]).sum(-1)).clamp(0, 1)
        torch.testing.assert_close(cos_mask(s)[0, 0], want)
        torch.testing.assert_close(cos_mask(5 * s), cos_mask(s))  # sun direction need not be unit

    def test_convention_zero_without_sun(self):
        s = torch.stack([_dir(30.0, 0.0), _dir(30.0, 0.0)])
        m = cos_mask(s, present=torch.tensor([False, True]))
        assert float(m[0].abs().sum()) == 0 and float(m[1].sum()) > 0
        assert float(cos_mask(torch.zeros(1, 3)).abs().sum()) == 0

    def test_convention_lit_half(self):
        """Exactly the hemisphere opposite the sun is > 0: a zenith sun lights the lower half of the panorama."""
        m = cos_mask(torch.tensor([[0.0, 0.0, 1.0]]))[0, 0]
        assert (m[:32] == 0).all() and (m[32:] > 0).all()
        torch.testing.assert_close(m[63], torch.full((128,), math.cos(math.radians(1.40625))))


class TestRefineSun:
    def test_smoke(self):
        d, k = refine_sun(_one_hot([100]))
        assert k.tolist() == [100]
        torch.testing.assert_close(d.norm(dim=-1), torch.ones(1))

    @pytest.mark.parametrize("B", [1, 2, 6])
    @pytest.mark.parametrize("n", [N_CELLS, N_CLASSES])
    def test_cardinality(self, B, n):
        d, k = refine_sun(torch.rand(B, n))
        assert d.shape == (B, 3) and k.shape == (B,) and k.dtype == torch.int64

    def test_exception(self):
        with pytest.raises((RuntimeError, ValueError)):
            refine_sun(torch.rand(2, 100))

    @pytest.mark.parametrize("k", [0, 31, 32, 100, 224, 255])
    def test_one_hot_is_cell_centre(self, k):
        d, kk = refine_sun(_one_hot([k]))
        el, az = cell_to_elaz(torch.tensor([k]))
        torch.testing.assert_close(d, elaz_to_dir(el, az), atol=1e-6, rtol=0)
        assert kk.tolist() == [k]

    @given(k=st.integers(0, 255), w=st.lists(st.floats(0.0, 1.0), min_size=8, max_size=8),
           rest=st.floats(0.0, 1.0), dominance=st.floats(2.0, 50.0), seed=st.integers(0, 2 ** 16))
    def test_inside_argmax_cell(self, k, w, rest, dominance, seed):
        """With the argmax cell holding at least twice its neighbours' mass, the direction stays in that cell.

        Mass outside the 3x3 neighbourhood and on the no-sun class is ignored. In the zenith band the mean of
        direction vectors is pulled in azimuth by band-1 neighbours (3x the horizontal component), so there the
        argmax must hold 4x its neighbours' mass (an azimuth error there is a small angle on the sphere).
        """
        i, j = divmod(k, 32)
        dominance = dominance if i > 0 else 2 * dominance
        p = torch.zeros(N_CLASSES, dtype=torch.float64)
        n_idx = [(i + di) * 32 + (j + dj) % 32 for di in (-1, 0, 1) for dj in (-1, 0, 1)
                 if (di, dj) != (0, 0) and 0 <= i + di < 8]
        for idx, wi in zip(n_idx, w):
            p[idx] = wi
        p[k] = dominance * float(p.sum()) + 1e-3
        far = torch.rand(N_CLASSES, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) * rest * 1e-3
        far[n_idx + [k]] = 0
        p = p + far
        p[NO_SUN] = 10.0 * float(p.sum())  # ignored here
        d, kk = refine_sun(p[None])
        assert int(kk) == k
        el, az = dir_to_elaz(d)
        assert int(elaz_to_cell(el, az)) == k
        assert abs(float(d.norm()) - 1) < 1e-5

    @given(k=st.integers(0, 255), w=st.lists(st.floats(0.0, 1.0), min_size=9, max_size=9))
    def test_within_neighbourhood(self, k, w):
        """Any weights on the 3x3 neighbourhood: the estimate is no farther from the argmax centre than a neighbour."""
        i, j = divmod(k, 32)
        p = torch.zeros(N_CLASSES, dtype=torch.float64)
        nbrs = [(i + di) * 32 + (j + dj) % 32 for di in (-1, 0, 1) for dj in (-1, 0, 1) if 0 <= i + di < 8]
        for idx, wi in zip(nbrs, w):
            p[idx] = wi
        p[k] = float(p.max()) + 1e-3
        d, kk = refine_sun(p[None])
        assert int(kk) == k
        centres = elaz_to_dir(*cell_to_elaz(torch.tensor(nbrs)))
        c0 = elaz_to_dir(*cell_to_elaz(torch.tensor(k)))
        max_sep = float(torch.acos((centres @ c0).clamp(-1, 1)).max())
        assert float(torch.acos((d[0] @ c0).clamp(-1, 1))) <= max_sep + 1e-4

    @pytest.mark.parametrize("i", range(8))
    def test_convention_wrap_at_180(self, i):
        """Mass split over cells (i, 0) and (i, 31) averages to az = +-180 deg, not 0."""
        p = torch.zeros(1, N_CLASSES)
        p[0, 32 * i + 0] = 0.5
        p[0, 32 * i + 31] = 0.5
        d, _ = refine_sun(p)
        el, az = dir_to_elaz(d)
        assert abs(math.degrees(float(az))) == pytest.approx(180.0, abs=1e-3)
        assert math.degrees(float(el)) == pytest.approx(90 - (i + 0.5) * CELL_DEG, abs=1.0)
        p2 = p.clone()
        p2[0, 32 * i + 0] = 0.6
        p2[0, 32 * i + 31] = 0.4
        _, az2 = dir_to_elaz(refine_sun(p2)[0])
        assert -180.0 < math.degrees(float(az2)) < -174.375  # pulled from cell 0's centre toward the seam

    def test_symmetric_split_forward(self):
        p = torch.zeros(1, N_CLASSES)
        p[0, 32 * 3 + 15] = 0.5
        p[0, 32 * 3 + 16] = 0.5
        _, az = dir_to_elaz(refine_sun(p)[0])
        assert float(az) == pytest.approx(0.0, abs=1e-5)

    def test_sub_cell(self):
        """Neighbour mass moves the estimate below the cell size, toward the neighbour."""
        p = torch.zeros(1, N_CLASSES)
        p[0, 32 * 4 + 10] = 0.7
        p[0, 32 * 4 + 11] = 0.3
        el, az = dir_to_elaz(refine_sun(p)[0])
        c_el, c_az = cell_to_elaz(torch.tensor(32 * 4 + 10))
        assert 0.5 < math.degrees(float(az - c_az)) < HALF_CELL_DEG
        assert abs(math.degrees(float(el - c_el))) < 0.5

    def test_zenith_band_drops_outside_neighbours(self):
        p = torch.zeros(1, N_CLASSES)
        p[0, 5] = 1.0
        p[0, 32 + 5] = 0.2
        d, _ = refine_sun(p)
        el, _ = dir_to_elaz(d)
        assert torch.isfinite(d).all() and 0 < float(el) < math.pi / 2

    def test_all_zero_is_finite(self):
        d, k = refine_sun(torch.zeros(2, N_CLASSES))
        assert torch.isfinite(d).all()
        torch.testing.assert_close(d.norm(dim=-1), torch.ones(2))

    def test_batch_independent(self):
        p = torch.rand(3, N_CLASSES, generator=torch.Generator().manual_seed(0))
        d, k = refine_sun(p)
        d1, k1 = refine_sun(p[1:2])
        torch.testing.assert_close(d[1:2], d1)
        assert torch.equal(k[1:2], k1)


class TestTopKCells:
    def test_smoke(self):
        p = torch.zeros(1, N_CLASSES)
        p[0, [7, 40, 200, NO_SUN]] = torch.tensor([0.2, 0.3, 0.1, 0.4])
        el, az, prob = top_k_cells(p, 3)
        torch.testing.assert_close(prob, torch.tensor([[0.3, 0.2, 0.1]]))  # the no-sun class is not a cell
        cel, caz = cell_to_elaz(torch.tensor([[40, 7, 200]]))
        torch.testing.assert_close(el, cel)
        torch.testing.assert_close(az, caz)

    @pytest.mark.parametrize("B", [1, 3])
    @pytest.mark.parametrize("k", [1, 3, 5])
    def test_cardinality(self, B, k):
        outs = top_k_cells(torch.rand(B, N_CLASSES), k)
        assert all(o.shape == (B, k) for o in outs)

    def test_exception(self):
        with pytest.raises(RuntimeError):
            top_k_cells(torch.rand(1, N_CLASSES), 300)

    def test_sorted(self):
        _, _, p = top_k_cells(torch.rand(4, N_CLASSES), 6)
        assert (p[:, 1:] <= p[:, :-1]).all()


class TestSplatSun:
    @pytest.mark.parametrize("height", [PANO_H, DOME_H])
    def test_smoke(self, height):
        out = splat_sun(torch.zeros(1, 3, height, PANO_W), _dir(40.0, 10.0)[None], torch.ones(1, 3))
        assert (out > 0).sum() == 3

    @pytest.mark.parametrize("B", [1, 2, 4])
    @pytest.mark.parametrize("height", [PANO_H, DOME_H])
    def test_cardinality(self, B, height):
        out = splat_sun(torch.rand(B, 3, height, PANO_W), torch.rand(B, 3) + 0.1, torch.rand(B, 3))
        assert out.shape == (B, 3, height, PANO_W)

    @given(el=st.floats(0.0, math.pi / 2), az=azs, E=st.lists(st.floats(0.0, 1e4), min_size=3, max_size=3),
           height=st.sampled_from([PANO_H, DOME_H]))
    def test_energy_conserved(self, el, az, E, height):
        """sum(pano * Omega) grows by exactly E, in the pixel that contains the sun (E / Omega there)."""
        pano = torch.rand(1, 3, height, PANO_W, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        s = elaz_to_dir(torch.tensor(el, dtype=torch.float64), torch.tensor(az, dtype=torch.float64))[None]
        E_t = torch.tensor([E], dtype=torch.float64)
        out = splat_sun(pano, s, E_t)
        om = solid_angle(height, dtype=torch.float64)
        gained = ((out - pano) * om).sum(dim=(-2, -1))
        torch.testing.assert_close(gained, E_t, rtol=1e-9, atol=1e-9)
        row, col = dir_to_pixel(s, height)
        changed = (out != pano).any(1)[0]
        assert changed.sum() <= 1
        if changed.any():
            assert bool(changed[row, col])
        torch.testing.assert_close(out[0, :, row[0], col[0]] - pano[0, :, row[0], col[0]], E_t[0] / om[row[0], col[0]])

    def test_float32_energy(self):
        pano = torch.zeros(2, 3, PANO_H, PANO_W)
        s = torch.stack([_dir(89.5, 0.0), _dir(1.0, 179.99)])
        E = torch.tensor([[100.0, 50.0, 10.0], [1.0, 2.0, 3.0]])
        out = splat_sun(pano, s, E)
        torch.testing.assert_close((out * solid_angle(PANO_H)).sum(dim=(-2, -1)), E, rtol=1e-6, atol=0)

    def test_not_in_place(self):
        pano = torch.zeros(1, 3, PANO_H, PANO_W)
        splat_sun(pano, _dir(40.0, 10.0)[None], torch.ones(1, 3))
        assert float(pano.abs().sum()) == 0

    def test_zero_irradiance_adds_nothing(self):
        pano = torch.rand(2, 3, DOME_H, PANO_W)
        out = splat_sun(pano, torch.stack([_dir(40.0, 10.0), _dir(10.0, -90.0)]), torch.zeros(2, 3))
        assert torch.equal(out, pano)

    def test_below_horizon_not_on_dome(self):
        pano = torch.zeros(1, 3, DOME_H, PANO_W)
        out = splat_sun(pano, _dir(-10.0, 10.0)[None], torch.ones(1, 3))
        assert float(out.abs().sum()) == 0
        full = splat_sun(torch.zeros(1, 3, PANO_H, PANO_W), _dir(-10.0, 10.0)[None], torch.ones(1, 3))
        assert float((full * solid_angle(PANO_H)).sum()) == pytest.approx(3.0, rel=1e-6)

    def test_batch_pixels(self):
        s = torch.stack([_dir(40.0, 10.0), _dir(70.0, -150.0)])
        out = splat_sun(torch.zeros(2, 3, PANO_H, PANO_W), s, torch.ones(2, 3))
        row, col = dir_to_pixel(s, PANO_H)
        for b in range(2):
            nz = out[b, 0].nonzero().tolist()
            assert nz == [[int(row[b]), int(col[b])]]


class TestMeanSunDirection:
    """The reported sun direction: the normalised probability-weighted mean of all 256 cell centres."""

    @pytest.mark.parametrize("k", [0, 31, 32, 100, 224, 255])
    def test_one_hot_is_cell_centre(self, k):
        d = mean_sun_direction(_one_hot([k]))
        torch.testing.assert_close(d, elaz_to_dir(*cell_to_elaz(torch.tensor([k]))), atol=1e-6, rtol=0)

    @pytest.mark.parametrize("B", [1, 3])
    @pytest.mark.parametrize("n", [N_CELLS, N_CLASSES])
    def test_cardinality_and_unit(self, B, n):
        d = mean_sun_direction(torch.rand(B, n))
        assert d.shape == (B, 3)
        torch.testing.assert_close(d.norm(dim=-1), torch.ones(B))

    def test_exception(self):
        with pytest.raises(ValueError, match="probs"):
            mean_sun_direction(torch.rand(2, 100))

    def test_no_sun_class_ignored(self):
        p = torch.rand(1, N_CLASSES, generator=torch.Generator().manual_seed(3))
        q = p.clone()
        q[0, NO_SUN] *= 1000.0
        torch.testing.assert_close(mean_sun_direction(p), mean_sun_direction(q))

    def test_scale_invariant(self):
        p = torch.rand(2, N_CELLS, generator=torch.Generator().manual_seed(4))
        torch.testing.assert_close(mean_sun_direction(p), mean_sun_direction(37.0 * p))

    @given(shift=st.integers(1, 31), seed=st.integers(0, 2 ** 16))
    def test_equivariant_to_azimuth_roll(self, shift, seed):
        """Rolling the azimuth bands by s cells turns the direction by s * 11.25 degrees about z."""
        p = torch.rand(1, SUN_ROWS, SUN_COLS, generator=torch.Generator().manual_seed(seed), dtype=torch.float64) ** 4
        d0 = mean_sun_direction(p.flatten(1))
        d1 = mean_sun_direction(torch.roll(p, shift, dims=2).flatten(1))
        a = math.radians(shift * CELL_DEG)
        # azimuth is measured from +y toward +x (SPEC §2.1): a positive turn maps (x, y) -> (x cos + y sin, y cos - x sin)
        el0, az0 = dir_to_elaz(d0)
        el1, az1 = dir_to_elaz(d1)
        assert float(el1) == pytest.approx(float(el0), abs=1e-4)
        diff = math.remainder(float(az1 - az0) - a, 2 * math.pi)
        assert abs(diff) < 1e-4 or float(el0) > math.radians(89.99)

    @pytest.mark.parametrize("i", range(8))
    def test_wrap_at_180(self, i):
        """Mass split over cells (i, 0) and (i, 31) points at az = +-180 deg, not 0."""
        p = torch.zeros(1, N_CLASSES)
        p[0, 32 * i + 0] = 0.5
        p[0, 32 * i + 31] = 0.5
        _, az = dir_to_elaz(mean_sun_direction(p))
        assert abs(math.degrees(float(az))) == pytest.approx(180.0, abs=1e-3)

    def test_hedges_between_distant_modes(self):
        """Two equal modes 90 degrees apart in azimuth in the bottom band: the estimate lies midway between them
        (equally far from each, within 45 degrees), where refine_sun commits to one of them."""
        p = torch.zeros(1, N_CLASSES)
        a, b = 7 * 32 + 8, 7 * 32 + 16  # bottom band, azimuth centres 90 degrees apart
        p[0, a] = 0.5
        p[0, b] = 0.5
        ca, cb = (elaz_to_dir(*cell_to_elaz(torch.tensor(k))) for k in (a, b))
        d = mean_sun_direction(p)[0]
        ang = lambda u, v: math.degrees(math.acos(float((u @ v).clamp(-1, 1))))  # noqa: E731
        assert ang(d, ca) == pytest.approx(ang(d, cb), abs=1e-4)
        assert 40.0 < ang(d, ca) < 45.0
        r = refine_sun(p)[0][0]
        assert min(ang(r, ca), ang(r, cb)) < 1e-3

    def test_cancelling_mass_falls_back_to_refine(self):
        """Opposite cells of equal weight cancel horizontally but not vertically (the grid is the upper hemisphere);
        only an all-zero distribution has no mean: then it is refine_sun's answer, finite."""
        z = torch.zeros(2, N_CLASSES)
        d = mean_sun_direction(z)
        assert torch.isfinite(d).all()
        torch.testing.assert_close(d, refine_sun(z)[0])



class TestMirrorSunProbs:
    def test_involution_and_mass(self):
        p = torch.rand(3, N_CLASSES, generator=torch.Generator().manual_seed(8))
        torch.testing.assert_close(mirror_sun_probs(mirror_sun_probs(p)), p)
        torch.testing.assert_close(mirror_sun_probs(p).sum(1), p.sum(1))
        torch.testing.assert_close(mirror_sun_probs(p)[:, NO_SUN], p[:, NO_SUN])

    @pytest.mark.parametrize("k", [0, 15, 16, 31, 100, 255])
    def test_cell_maps_to_mirrored_direction(self, k):
        """A one-hot at cell k goes to the cell whose centre is k's centre with x -> -x (az -> -az)."""
        q = mirror_sun_probs(_one_hot([k]))
        (k2,) = q[0, :N_CELLS].nonzero()[0].tolist()
        c = elaz_to_dir(*cell_to_elaz(torch.tensor([k, k2])))
        torch.testing.assert_close(c[1], c[0] * torch.tensor([-1.0, 1.0, 1.0]), atol=1e-6, rtol=0)

    def test_exception(self):
        with pytest.raises(ValueError, match="probs"):
            mirror_sun_probs(torch.rand(2, N_CELLS))


class TestSolidAngleNormalisedSun:
    """sun_patch_scale / sun_radiance / sun_patch_target: the solid-angle-normalised D_sun convention."""

    @staticmethod
    def _dirs(el_deg):
        el = torch.tensor([math.radians(e) for e in el_deg])
        return elaz_to_dir(el, torch.full_like(el, 0.3)).float()

    def test_scale_is_the_solid_angle_ratio_and_one_at_the_reference_row(self):
        from model.lighting.sun import SUN_REF_ROW, sun_patch_scale

        d = self._dirs([2.0, 30.0, 43.6, 70.0, 89.0])
        row, _ = dir_to_pixel(d, DOME_H)
        om = solid_angle(DOME_H)[:, 0]
        assert torch.allclose(sun_patch_scale(d), om[SUN_REF_ROW] / om[row])
        assert int(row[2]) == SUN_REF_ROW and float(sun_patch_scale(d)[2]) == pytest.approx(1.0)
        s = sun_patch_scale(d)
        assert bool((s[1:] > s[:-1]).all())  # grows toward the zenith, where pixels are smallest

    def test_same_patch_same_irradiance_at_every_elevation(self):
        """A given decoder patch integrates to (nearly) the same energy wherever the sun is, once normalised; raw
        radiance falls with the pixels' solid angle (about cos(elevation))."""
        from model.eval.metrics import sun_energy
        from model.lighting.sun import sun_radiance
        from model.lighting.tonemap import tonemap

        d = self._dirs([10.0, 35.0, 60.0, 80.0])
        M = sun_mask(d)
        u = tonemap(torch.full((4, 3, DOME_H, PANO_W), 400.0)) * M  # the same values in every patch
        E_norm = sun_energy(sun_radiance(u, d, True), d).mean(1)
        E_raw = sun_energy(sun_radiance(u, d, False), d).mean(1)
        assert float(E_norm.max() / E_norm.min()) < 1.15
        assert float(E_raw[0] / E_raw[3]) > 4.0  # cos 10 / cos 80 = 5.7 (the patch spans 8 rows)

    def test_target_inverts_radiance(self):
        from model.lighting.sun import sun_patch_target, sun_radiance
        from model.lighting.tonemap import tonemap

        d = self._dirs([5.0, 50.0, 85.0])
        H = torch.rand(3, 3, DOME_H, PANO_W) * 100
        for norm in (False, True):
            back = sun_radiance(tonemap(sun_patch_target(H, d, norm)), d, norm)
            assert torch.allclose(back, H, rtol=1e-4, atol=1e-4)
