"""model.eval.metrics on hand-made tensors (STYLE §9, §12)."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from model.eval import metrics as M
from model.lighting.frame import elaz_to_dir
from model.lighting.panorama import DOME_H, PANO_H, PANO_W, dir_to_pixel, pano_directions, solid_angle
from model.lighting.sun import splat_sun


def d(el_deg, az_deg):
    return elaz_to_dir(torch.tensor(math.radians(el_deg)), torch.tensor(math.radians(az_deg)))


def dirs(*pairs):
    return torch.stack([d(e, a) for e, a in pairs])


class TestSunDirectionErrors:
    def test_smoke(self):
        e = M.sun_direction_errors(dirs((30, 40)), dirs((30, 40)))
        assert set(e) == {"E_ang", "E_az", "E_el"}
        for v in e.values():
            assert v.shape == (1,) and abs(float(v[0])) < 1e-3

    def test_ninety_degrees(self):
        e = M.sun_direction_errors(dirs((0, 90), (90, 0), (0, 0)), dirs((0, 0), (0, 0), (0, -90)))
        assert torch.allclose(e["E_ang"], torch.tensor([90.0, 90.0, 90.0]), atol=1e-4)
        assert torch.allclose(e["E_az"][[0, 2]], torch.tensor([90.0, 90.0]), atol=1e-4)
        assert torch.allclose(e["E_el"][1], torch.tensor(90.0), atol=1e-4)

    def test_convention_azimuth_wraps(self):
        e = M.sun_direction_errors(dirs((10, 179), (10, -179), (10, 0)), dirs((10, -179), (10, 179), (10, 180)))
        assert torch.allclose(e["E_az"], torch.tensor([-2.0, 2.0, 180.0]), atol=1e-3)
        assert (e["E_az"] > -180).all() and (e["E_az"] <= 180).all()
        assert e["E_ang"][0] < 2.0  # near-opposite azimuth numbers, nearly the same direction

    def test_convention_elevation_sign(self):
        e = M.sun_direction_errors(dirs((40, 10)), dirs((30, 10)))
        assert torch.allclose(e["E_el"], torch.tensor([10.0]), atol=1e-4)

    def test_cardinality(self):
        for B in (0, 1, 5):
            e = M.sun_direction_errors(torch.randn(B, 3), torch.randn(B, 3))
            assert all(v.shape == (B,) for v in e.values())

    def test_opposite(self):
        e = M.sun_direction_errors(dirs((0, 0)), dirs((0, 180)))
        assert torch.allclose(e["E_ang"], torch.tensor([180.0]), atol=1e-4)

    @given(st.floats(-89, 89), st.floats(-180, 180), st.floats(-89, 89), st.floats(-180, 180), st.floats(-180, 180))
    def test_property_bounds_and_rotation(self, e1, a1, e2, a2, rot):
        e = M.sun_direction_errors(dirs((e1, a1)), dirs((e2, a2)))
        assert 0 <= float(e["E_ang"][0]) <= 180 + 1e-4
        assert float(e["E_ang"][0]) >= abs(e1 - e2) - 1e-3  # an elevation difference is a lower bound
        er = M.sun_direction_errors(dirs((e1, a1 + rot)), dirs((e2, a2 + rot)))  # rotation about z
        assert abs(float(er["E_ang"][0]) - float(e["E_ang"][0])) < 1e-2


class TestNoSunAccuracy:
    def test_smoke(self):
        r = M.no_sun_accuracy(torch.tensor([True, False, True, False]), torch.tensor([True, False, False, True]))
        assert r == {"accuracy": 0.5, "no_sun_recall": 0.5, "sun_recall": 0.5, "n": 4}

    def test_empty_class_is_nan(self):
        r = M.no_sun_accuracy(torch.tensor([True]), torch.tensor([True]))
        assert r["accuracy"] == 1.0 and math.isnan(r["no_sun_recall"])


class TestSunWindowMask:
    def test_smoke(self):
        s = dirs((30, 20))
        m = M.sun_window_mask(s, height=PANO_H)
        assert m.shape == (1, 1, PANO_H, PANO_W) and m.dtype == torch.bool and int(m.sum()) == 9
        r, c = dir_to_pixel(s, PANO_H)
        assert m[0, 0, r - 1:r + 2, c - 1:c + 2].all()

    def test_convention_wraps_in_azimuth(self):
        m = M.sun_window_mask(dirs((30, -179.9)), height=DOME_H)[0, 0]
        cols = m.any(0).nonzero().flatten().tolist()
        assert cols == [0, 1, 127]

    def test_convention_clipped_at_zenith(self):
        m = M.sun_window_mask(dirs((89.5, 0)), height=DOME_H)
        assert int(m.sum()) == 6 and m[0, 0, 0].any()

    def test_absent(self):
        m = M.sun_window_mask(dirs((30, 0), (30, 0)), torch.tensor([True, False]), DOME_H)
        assert int(m[0].sum()) == 9 and int(m[1].sum()) == 0

    def test_radius(self):
        assert int(M.sun_window_mask(dirs((30, 0)), radius=4).sum()) == 81


class TestPanoErrors:
    def test_identical(self):
        P = torch.rand(2, 3, PANO_H, PANO_W)
        mae, rmse = M.pano_errors(P, P.clone())
        assert mae.shape == rmse.shape == (2,) and (mae == 0).all() and (rmse == 0).all()

    def test_constant_offset(self):
        P = torch.rand(2, 3, DOME_H, PANO_W)
        mae, rmse = M.pano_errors(P + 0.25, P)
        assert torch.allclose(mae, torch.full((2,), 0.25), atol=1e-6)
        assert torch.allclose(rmse, torch.full((2,), 0.25), atol=1e-6)

    def test_per_panorama_mean(self):
        P = torch.zeros(2, 3, PANO_H, PANO_W)
        Q = P.clone()
        Q[0, :, 10, 10] = 8.0  # one pixel, three channels of panorama 0
        mae, rmse = M.pano_errors(Q, P)
        n = 3 * PANO_H * PANO_W
        assert torch.allclose(mae, torch.tensor([24.0 / n, 0.0]))
        assert torch.allclose(rmse, torch.tensor([math.sqrt(3 * 64.0 / n), 0.0]))

    def test_exclusion_removes_sun(self):
        s = dirs((40, -100))
        gt = torch.ones(1, 3, PANO_H, PANO_W)
        pred = splat_sun(gt, s, torch.full((1, 3), 5.0))
        assert M.pano_errors(pred, gt)[1] > 10
        mae, rmse = M.pano_errors(pred, gt, M.sun_window_mask(s, height=PANO_H))
        assert float(mae) == 0 and float(rmse) == 0

    def test_exception(self):
        with pytest.raises(ValueError):
            M.pano_errors(torch.zeros(1, 3, 64, 128), torch.zeros(1, 3, 32, 128))

    def test_log_space(self):
        P = torch.rand(2, 3, PANO_H, PANO_W) * 100
        assert (M.log_pano_errors(P, P)[0] == 0).all()
        mae_small, _ = M.log_pano_errors(P * 1.1, P)
        mae_big, _ = M.log_pano_errors(P * 2.0, P)
        assert 0 < float(mae_small[0]) < float(mae_big[0])
        # log space compresses: a 10^4 error on one pixel costs little
        Q = P.clone()
        Q[:, :, 5, 5] += 1e4
        assert float(M.log_pano_errors(Q, P)[0][0]) < 1e-3


class TestSunEnergy:
    @pytest.mark.parametrize("el,az", [(30, 20), (5, -179.9), (88, 100), (60, 179.9)])
    def test_splat_on_constant_sky(self, el, az):
        s = dirs((el, az))
        E = torch.tensor([[3.0, 2.0, 1.0]])
        for H in (DOME_H, PANO_H):
            P = splat_sun(torch.full((1, 3, H, PANO_W), 0.7), s, E)
            assert torch.allclose(M.sun_energy(P, s), E, rtol=1e-4)

    def test_smooth_sky(self):
        s = dirs((35, -60))
        el = math.pi / 2 - (torch.arange(DOME_H) + 0.5) / PANO_H * math.pi
        sky = (0.5 + 0.5 * torch.sin(el))[None, None, :, None].expand(1, 3, DOME_H, PANO_W)
        E = torch.tensor([[10.0, 10.0, 10.0]])
        got = M.sun_energy(splat_sun(sky, s, E), s)
        assert torch.allclose(got, E, rtol=0.02)

    def test_energy_ratio_with_itself_is_zero(self):
        s = dirs((50, 10), (20, 170))
        P = splat_sun(torch.rand(2, 3, DOME_H, PANO_W), s, torch.rand(2, 3) * 20 + 1)
        E = M.sun_energy(P, s)
        assert torch.allclose(M.sun_energy_log_ratio(E, E), torch.zeros(2), atol=1e-6)

    def test_ratio_scales(self):
        s = dirs((50, 10))
        P = splat_sun(torch.ones(1, 3, DOME_H, PANO_W), s, torch.full((1, 3), 4.0))
        Q = splat_sun(torch.ones(1, 3, DOME_H, PANO_W), s, torch.full((1, 3), 8.0))
        r = M.sun_energy_log_ratio(M.sun_energy(Q, s), M.sun_energy(P, s))
        assert torch.allclose(r, torch.tensor([math.log(2.0)]), atol=1e-4)

    def test_spread_sun_counts_whole_patch(self):
        """A decoded sun spread over an 8x8 M_sun-like patch is integrated entirely."""
        s = dirs((40, 0))
        r, c = dir_to_pixel(s, DOME_H)
        P = torch.ones(1, 3, DOME_H, PANO_W)
        P[0, :, r - 4:r + 4, c - 4:c + 4] += 100.0
        om = solid_angle(DOME_H)[r - 4:r + 4, c - 4:c + 4].sum()
        assert torch.allclose(M.sun_energy(P, s), (100.0 * om).expand(1, 3), rtol=1e-4)

    def test_absent_is_zero(self):
        s = dirs((50, 10))
        P = splat_sun(torch.ones(1, 3, DOME_H, PANO_W), s, torch.full((1, 3), 4.0))
        assert (M.sun_energy(P, s, torch.tensor([False])) == 0).all()


class TestVisibilityAccuracy:
    def test_smoke(self):
        pred = torch.tensor([1, 0, -1, -1, 1, 0])
        gt = torch.tensor([True, False, True, False, False, True])
        r = M.visibility_accuracy(pred, gt)
        assert r["n"] == 6
        assert r["accuracy"] == pytest.approx(3 / 6)  # uncertain -> lit: right, right, right, wrong, wrong, wrong
        assert r["accuracy_strict"] == pytest.approx(2 / 6)
        assert r["accuracy_confident"] == pytest.approx(2 / 4)
        assert r["uncertain_fraction"] == pytest.approx(2 / 6)
        assert r["lit_recall"] == pytest.approx(2 / 3) and r["shadowed_recall"] == pytest.approx(1 / 3)

    def test_uncertain_decided_by_soft_visibility(self):
        pred = torch.tensor([1, 0, -1, -1, 1, 0])
        gt = torch.tensor([True, False, True, False, False, True])
        r = M.visibility_accuracy(pred, gt, torch.tensor([0.9, 0.1, 0.7, 0.2, 0.8, 0.3]))
        assert r["accuracy"] == pytest.approx(4 / 6)  # both uncertain ones decided right by p_vis
        assert r["accuracy_uncertain_as_lit"] == pytest.approx(3 / 6)
        r = M.visibility_accuracy(pred, gt, torch.tensor([0.9, 0.1, 0.3, 0.6, 0.8, 0.3]))
        assert r["accuracy"] == pytest.approx(2 / 6)  # both decided wrong
        assert r["accuracy_strict"] == pytest.approx(2 / 6)

    def test_empty(self):
        r = M.visibility_accuracy(torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.bool))
        assert r["n"] == 0 and math.isnan(r["accuracy"])


class TestMasks:
    def test_iou_and_accuracy(self):
        p = torch.tensor([[0.9, 0.9, 0.1, 0.1]])
        g = torch.tensor([[1.0, 0.0, 0.0, 0.0]])
        assert float(M.mask_iou(p, g)[0]) == pytest.approx(0.5)
        assert float(M.mask_accuracy(p, g)[0]) == pytest.approx(0.75)
        assert float(M.mask_iou(torch.zeros(1, 4), torch.zeros(1, 4))[0]) == 1.0


class TestRenderSphere:
    def test_smoke(self):
        out, inside = M.render_sphere(torch.ones(2, 3, PANO_H, PANO_W), "diffuse", size=16)
        assert inside.shape == (16, 16) and out.shape == (2, 3, int(inside.sum()))

    def test_constant_diffuse(self):
        """A constant environment c lights a diffuse sphere to c * albedo everywhere (irradiance pi c)."""
        out, _ = M.render_sphere(torch.full((1, 3, PANO_H, PANO_W), 2.5), "diffuse", size=32)
        assert torch.allclose(out, torch.full_like(out, 2.5 * M.DIFFUSE_ALBEDO), rtol=0.01)

    def test_constant_glossy_centre(self):
        out, inside = M.render_sphere(torch.full((1, 3, PANO_H, PANO_W), 2.0), "glossy", size=32)
        idx = inside.flatten().nonzero().flatten()
        centre = (idx == 15 * 32 + 15).nonzero().item()
        assert float(out[0, 0, centre]) == pytest.approx(2.0, rel=0.02)

    def test_point_light_matches_lambert(self):
        s = dirs((20, -150))
        P = splat_sun(torch.zeros(1, 3, PANO_H, PANO_W), s, torch.full((1, 3), 3.0))
        out, inside = M.render_sphere(P, "diffuse", size=24)
        n, _ = M.sphere_normals(24)
        r, c = dir_to_pixel(s, PANO_H)
        w = pano_directions(PANO_H)[r, c][0]  # the splat sits at the pixel centre's direction
        want = M.DIFFUSE_ALBEDO / math.pi * 3.0 * (n[inside] @ w).clamp_min(0)
        assert torch.allclose(out[0, 0], want, rtol=1e-4, atol=1e-6)

    def test_convention_view_and_sides(self):
        """The viewer is at -y (behind the camera looks forward): a light at +x brightens the image's right half,
        a light at +y (ahead, behind the sphere) leaves the visible face dark except the rim."""
        right = splat_sun(torch.zeros(1, 3, PANO_H, PANO_W), dirs((0.5, 90)), torch.ones(1, 3))
        img = torch.zeros(24 * 24)
        out, inside = M.render_sphere(right, "diffuse", size=24)
        img[inside.flatten()] = out[0, 0]
        img = img.reshape(24, 24)
        assert img[:, 12:].sum() > 0 and img[:, :12].sum() == 0
        toward_viewer = splat_sun(torch.zeros(1, 3, PANO_H, PANO_W), dirs((0.5, 180)), torch.ones(1, 3))
        behind = splat_sun(torch.zeros(1, 3, PANO_H, PANO_W), dirs((0.5, 0)), torch.ones(1, 3))
        a, _ = M.render_sphere(toward_viewer, "diffuse", size=24)
        b, _ = M.render_sphere(behind, "diffuse", size=24)
        assert a.sum() > 20 * b.sum()
        up = splat_sun(torch.zeros(1, 3, PANO_H, PANO_W), dirs((80, 0)), torch.ones(1, 3))
        img = torch.zeros(24 * 24)
        img[inside.flatten()] = M.render_sphere(up, "diffuse", size=24)[0][0, 0]
        img = img.reshape(24, 24)
        assert img[:12].sum() > 10 * img[12:].sum()  # image up = +z

    def test_relight_errors(self):
        P = torch.rand(2, 3, PANO_H, PANO_W)
        r = M.relight_errors(P, P, size=16)
        assert set(r) == {"diffuse", "glossy"}
        assert all((v == 0).all() for pair in r.values() for v in pair)
        r = M.relight_errors(P + 1.0, P, size=16)
        assert torch.allclose(r["diffuse"][0], torch.full((2,), M.DIFFUSE_ALBEDO), rtol=0.01)

    def test_exception(self):
        with pytest.raises(ValueError):
            M.render_sphere(torch.zeros(1, 3, DOME_H, PANO_W))
        with pytest.raises(ValueError):
            M.render_sphere(torch.zeros(1, 3, PANO_H, PANO_W), "mirror")


class TestSummarize:
    def test_smoke(self):
        assert M.summarize([1.0, 2.0, 3.0, 10.0]) == {"mean": 4.0, "median": 2.5, "n": 4}
        assert M.summarize([-3.0, 1.0, float("nan")], absolute=True) == {"mean": 2.0, "median": 2.0, "n": 2}
        r = M.summarize([])
        assert r["n"] == 0 and math.isnan(r["mean"])
