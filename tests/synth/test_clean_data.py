"""The clean-data generator: camera ranges and roll, views, OOD settings, exposure, tone curves, the denoiser and
photo-only samples (SPEC §3 "Clean photos")."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from model.splits import TEST_OOD_SCENES, VAL_OOD_SCENES, domain_of, reserved_seed
from model.synth import camera, city, sky
from tests.synth.conftest import H, W


class TestCameraAndViews:
    def test_roll_lowers_the_right_side(self):
        flat = camera.Camera(60.0, 0.0, 1.6)
        rolled = camera.Camera(60.0, 0.0, 1.6, roll_deg=5.0)
        p = np.array([[10.0, 50.0, 1.6]])  # right of centre, at the camera's height
        (_, y0), = camera.project(flat, p)
        (_, y1), = camera.project(rolled, p)
        assert abs(y0 - 120.0) < 1e-6 and y1 < y0 - 1  # the camera's right side goes down: the scene there rises

    def test_roll_rays_and_projection_invert(self):
        cam = camera.Camera(75.0, 12.0, 1.3, roll_deg=-4.0)
        xs, ys = np.array([3.5, 160.0, 311.25]), np.array([7.0, 120.0, 233.5])
        d = camera.camera_rays(cam, xs, ys)
        back = camera.project(cam, cam.origin + 7.0 * d)
        np.testing.assert_allclose(back, np.stack([xs, ys], -1), atol=1e-6)
        right, fwd, up = cam.basis()
        np.testing.assert_allclose([right @ fwd, right @ up, fwd @ up], 0, atol=1e-12)

    def test_view_stats_and_rule(self):
        t = np.concatenate([np.full(90, 12.0), np.full(10, np.inf)])
        v = camera.view_stats(t)
        assert v["sky_fraction"] == pytest.approx(0.10) and v["median_depth_m"] == pytest.approx(12.0)
        assert camera.view_ok(v)
        assert not camera.view_ok(camera.view_stats(np.full(100, 12.0)))  # no sky
        assert not camera.view_ok(camera.view_stats(np.concatenate([np.full(90, 2.0), np.full(10, np.inf)])))


class TestDomains:
    def test_ood_seeds(self):
        assert domain_of(VAL_OOD_SCENES[0]) == domain_of(TEST_OOD_SCENES[1] - 1) == "ood"
        assert domain_of(0) == domain_of(1_000_000) == domain_of(TEST_OOD_SCENES[1]) == "train"
        assert reserved_seed(VAL_OOD_SCENES[0]) == "validation" and reserved_seed(TEST_OOD_SCENES[0]) == "held-out"

    def test_ood_sky_is_reserved_and_leaves_the_rest(self):
        a, b = sky.sample_sky(7, 0, "clear"), sky.sample_sky(7, 0, "clear", domain="ood")
        assert a.sky_model == "hosek" and b.sky_model == "cie" and b.cie_type in sky.CIE_TYPES["clear"]
        assert (a.sun_el, a.sun_az, a.turbidity) == (b.sun_el, b.sun_az, b.turbidity)
        with pytest.raises(ValueError, match="domain"):
            sky.sample_sky(7, 0, domain="test")
        for s in range(40):  # training never draws the reserved model
            assert sky.sample_sky(s, s % 2).sky_model == "hosek"

    def test_cie_sky_shapes(self):
        d = sky.envmap_directions(64, 128)
        sun = sky.sun_vector(math.radians(40), 0.3)
        ov = sky.cie_sky(d, sun, 1)
        zen, hor = ov[0].mean(), ov[31].mean()  # row 31 of 64: just above the horizon
        assert 2.0 < zen / hor < 3.5  # CIE overcast: the zenith about 3x the horizon
        clear = sky.cie_sky(d, sun, 12)
        cos_g = (d * sun).sum(-1)
        up = d[..., 2] > 0.05
        assert clear[up & (cos_g > 0.99)].mean() > 5 * clear[up & (cos_g < 0)].mean()  # the circumsolar glow
        assert (sky.cie_sky(d, sun, 12)[d[..., 2] <= 0] == 0).all()

    def test_compose_cie_keeps_the_mean_luminance(self):
        d = sky.envmap_directions(32, 64)
        p = sky.sample_sky(3, 0, "clear", domain="ood")
        s = sky.sun_vector(p.sun_el, p.sun_az)
        hw = np.clip(sky.preetham(d, s, 3.0), 0, None) * (d[..., 2:] > 0)
        out = sky.compose(p, d, hw, np.array([1.0, 0.9, 0.8]))
        assert np.isfinite(out["env"]).all() and (out["env"] >= 0).all() and out["sunny"]

    def test_ood_city(self):
        lay = {city.generate_city(s, "ood").layout for s in range(2_000_000, 2_000_012)}
        assert "alley" in lay
        assert all(city.generate_city(s).layout != "alley" for s in range(12))
        m = city.generate_city(2_000_001, "ood").materials
        assert any(x.desc.endswith(":ood-paint") for x in m)
        with pytest.raises(ValueError, match="domain"):
            city.generate_city(0, "other")


class TestExposureAndTone:
    def test_exposure_rule(self):
        from model.synth.generate import EXPOSURE_EV_RANGE, EXPOSURE_PERCENTILE_RANGE, exposure, exposure_rule

        rules = [exposure_rule(s, 0) for s in range(200)]
        assert rules[5] == exposure_rule(5, 0) and rules[5] != exposure_rule(5, 1)
        ev = np.array([r["ev"] for r in rules])
        pc = np.array([r["percentile"] for r in rules])
        assert EXPOSURE_EV_RANGE[0] <= ev.min() and ev.max() <= EXPOSURE_EV_RANGE[1] and ev.std() > 0.4
        assert EXPOSURE_PERCENTILE_RANGE[0] <= pc.min() and pc.max() <= EXPOSURE_PERCENTILE_RANGE[1]
        img = np.random.default_rng(0).uniform(0, 2, (20, 20, 3))
        assert exposure(img, 97, 1.0) == pytest.approx(2 * exposure(img, 97, 0.0))

    def test_tone_curves(self):
        from model.synth.generate import tone_map

        x = np.linspace(0, 4, 200)[:, None, None] * np.ones((1, 1, 3))
        a, b = tone_map(x, "srgb"), tone_map(x, "filmic")
        assert (np.diff(b[:, 0, 0]) >= 0).all() and b.max() <= 1 and a.max() <= 1
        assert np.abs(a - b).max() > 0.1
        with pytest.raises(ValueError):
            tone_map(x, "log")


class TestDenoise:
    def test_denoise_with_aovs_removes_noise_and_keeps_the_sky(self):
        pytest.importorskip("pyoidn")
        from model.synth.denoise import denoise, noise_level, relative_error

        rng = np.random.default_rng(0)
        yy, xx = np.mgrid[0:96, 0:128]
        albedo = np.stack([0.2 + 0.5 * ((xx // 8 + yy // 8) % 2)] * 3, -1).astype(np.float32)
        normal = np.zeros((96, 128, 3), np.float32)
        normal[..., 2] = 1
        albedo[:16], normal[:16] = 0, 0  # sky rows
        clean = albedo * 0.8
        clean[:16] = 1.5
        noisy = (clean * rng.gamma(2.0, 0.5, clean.shape)).astype(np.float32)
        noisy[:16] = 1.5
        out = denoise(noisy, albedo, normal)
        assert relative_error(out, clean) < 0.3 * relative_error(noisy, clean)
        np.testing.assert_array_equal(out[:16], noisy[:16])
        assert noise_level(out) < noise_level(noisy)



class TestDenoiseStudy:
    def test_interior_leaves_out_the_edge_band(self):
        from model.synth.study import interior

        m = np.zeros((20, 30), bool)
        m[5:15, 10:30] = True  # touches the right border
        inner = interior(m, 2)
        ys, xs = np.nonzero(inner)
        assert (ys.min(), ys.max(), xs.min(), xs.max()) == (7, 12, 12, 29)  # the border extends the mask
        assert not (inner & ~m).any() and interior(m, 0).sum() == m.sum()

    def test_reference_floor_and_net_error(self):
        from model.synth.denoise import relative_error
        from model.synth.study import _floors, net, region_figures, region_masks

        rng = np.random.default_rng(3)
        truth = rng.uniform(0.5, 1.5, (120, 160, 3))
        h1, h2 = (truth + rng.normal(0, 0.2, truth.shape) for _ in range(2))
        ref = 0.5 * (h1 + h2)
        vis = np.zeros((120, 160), np.float32)
        vis[:, :80] = 1
        masks = region_masks(vis, np.ones((120, 160), bool))
        fl = _floors(h1, h2, masks)
        # the floor is the reference's own mean |error| against the truth, per region
        assert fl["floor_sun"] == pytest.approx(relative_error(ref, truth, vis > 0.5), rel=0.03)
        assert fl["floor_shadow"] == pytest.approx(relative_error(ref, truth, vis < 0.5), rel=0.03)
        x = truth + rng.normal(0, 0.1, truth.shape)
        fig = region_figures(x, ref, masks)
        assert fig["mare_sun"] > 1.2 * relative_error(x, truth, vis > 0.5)  # the noisy reference inflates it
        assert net(fig["mare_sun"], fl["floor_sun"]) == pytest.approx(relative_error(x, truth, vis > 0.5), rel=0.05)
        assert net(None, 0.1) is None and net(0.05, 0.1) == 0.0

    def test_probe_scores_leave_out_the_sun_window_and_split_surfaces(self):
        import torch

        from model.eval.metrics import sun_window_mask
        from model.synth.study import _pano_scores

        rng = np.random.default_rng(5)
        ref = [rng.uniform(0.2, 2.0, (64, 128, 3)).astype(np.float32) for _ in range(2)]
        surface = [np.zeros((64, 128), bool) for _ in range(2)]
        for m in surface:
            m[32:] = True  # the lower half is a surface
        sd = torch.tensor([[1.0, 0.0, 1.0], [0.0, 1.0, 1.0]]) / math.sqrt(2)
        ex = sun_window_mask(sd, torch.tensor([True, True]), 64)
        same = _pano_scores(ref, ref, ex, surface)
        assert same["log_mae"] == 0 and same["log_mae_surface"] == 0 and same["mare"] == 0
        x = [r.copy() for r in ref]
        for xi, e in zip(x, ex[:, 0].numpy()):
            xi[e] *= 1e3  # only inside the sun's window: left out of the log figures
        f = _pano_scores(x, ref, ex, surface)
        assert f["log_mae"] == 0 and f["log_mae_surface"] == 0 and f["mare"] > 0
        y = [r.copy() for r in ref]
        for yi in y:
            yi[:32] *= 2.0  # only the sky half
        g = _pano_scores(y, ref, ex, surface)
        assert g["log_mae"] > 0.01 and g["log_mae_surface"] == 0

    def test_probe_origins_reproduce_the_labels(self, renderer, cfg_factory):
        """The study re-renders a sample's probes from ``_probe_origins`` right after ``render_scene`` (the renderer
        still holds that scene and lighting): at the label's seed and spp that gives the label back, sun splat and
        visibility included."""
        from model.synth.generate import probe_labels, render_scene

        s = render_scene(renderer, 2_000_611, cfg_factory(condition="clear"))[0]
        O, meta = s["_probe_origins"], s["meta"]
        assert meta["sunny"] and O.shape == (len(meta["pixels"]), 3) and len(O) > 0
        spp = meta["render"]["probe_spp"]
        again, vis = probe_labels(renderer, O, np.asarray(meta["sun_direction"]), s["_sun_irradiance_raw"], True,
                                  meta["exposure_k"], spp, s["_probe_seed"])
        assert vis == [float(v) for v in meta["probe_sun_visible"]]
        np.testing.assert_allclose(np.stack(again), np.stack(s["locals"]), rtol=1e-5, atol=1e-6)

    def test_denoise_probes_in_place_matches_a_new_render(self, renderer, cfg_factory, tmp_path):
        """A 0.4.0 sample upgraded by ``denoise-probes`` carries the labels a 0.5.0 render of the seed writes, and
        the upgrade changes only surface pixels, is idempotent and drops the stale packed cache."""
        import dataclasses

        from model.exr import read_exr
        from model.synth.generate import render_scene, write_sample
        from model.synth.render import get_quality
        from model.synth.upgrade import denoise_probes

        q_old = get_quality("test")
        q_new = dataclasses.replace(q_old, probe_denoise=True)
        old = render_scene(renderer, 2_000_611, cfg_factory(condition="clear", quality=q_old))[0]
        new = render_scene(renderer, 2_000_611, cfg_factory(condition="clear", quality=q_new))[0]
        assert new["meta"]["render"]["probes_denoised"] and "probes_denoised" not in old["meta"]["render"]
        d = write_sample(old, tmp_path / "set")
        (tmp_path / "set" / ".packed").mkdir()
        assert denoise_probes(tmp_path / "set", progress=False) == {"upgraded": 1, "skipped": 0}
        assert not (tmp_path / "set" / ".packed").exists()
        changed = False
        for i, (a, b, m) in enumerate(zip(old["locals"], new["locals"], new["masks"])):
            up = read_exr(d / f"local_{i}.exr")
            np.testing.assert_allclose(up, b, rtol=1e-4, atol=1e-5)
            np.testing.assert_array_equal(up[~np.asarray(m, bool)], a[~np.asarray(m, bool)])  # sky as rendered
            changed |= bool(np.abs(up - a).max() > 1e-3)
        assert changed
        assert json.loads((d / "meta.json").read_text())["render"]["probes_denoised"]
        assert not list(d.glob(".orig_*")) and not list(d.glob(".tmp_*"))
        assert denoise_probes(tmp_path / "set", progress=False) == {"upgraded": 0, "skipped": 1}

    def test_denoise_probes_resumes_an_interrupted_sample_without_denoising_twice(self, renderer, cfg_factory,
                                                                                   tmp_path, monkeypatch):
        from model.exr import read_exr
        from model.synth import upgrade
        from model.synth.generate import render_scene, write_sample
        from model.synth.render import get_quality

        old = render_scene(renderer, 2_000_611, cfg_factory(condition="clear", quality=get_quality("test")))[0]
        ref = write_sample(old, tmp_path / "ref")
        upgrade.denoise_sample_probes(ref)
        d = write_sample(old, tmp_path / "set")
        real = upgrade.os.replace

        def crash_before_the_meta(src, dst):  # the labels are written, the process dies before meta.json
            if str(dst).endswith("meta.json"):
                raise KeyboardInterrupt
            return real(src, dst)

        monkeypatch.setattr(upgrade.os, "replace", crash_before_the_meta)
        with pytest.raises(KeyboardInterrupt):
            upgrade.denoise_sample_probes(d)
        monkeypatch.setattr(upgrade.os, "replace", real)
        assert upgrade.denoise_sample_probes(d)  # not marked done: runs again, from the kept originals
        for i in range(len(old["locals"])):
            np.testing.assert_array_equal(read_exr(d / f"local_{i}.exr"), read_exr(ref / f"local_{i}.exr"))

    def test_rendering_keeps_torch_on_one_thread_and_restores_it(self):
        import torch

        from model.synth.cli import one_torch_thread

        old = torch.get_num_threads()
        torch.set_num_threads(2)
        try:
            with one_torch_thread():
                assert torch.get_num_threads() == 1
            assert torch.get_num_threads() == 2
        finally:
            torch.set_num_threads(old)

class TestSamples:
    def test_photo_only_sample(self, renderer, tmp_path, capsys):
        from model.synth.cli import main

        out = tmp_path / "photos"
        args = ["generate", "--out", str(out), "--seeds", "2000620:2000621", "--lightings", "1", "--quality", "test",
                "--size", f"{W}x{H}", "--threads", "2", "--photo-only"]
        assert main(args) == 0
        files = {p.name for p in (out / "2000620_0").iterdir()}
        assert files == {"image.png", "sky.exr", "visibility.png", "meta.json"}
        m = json.loads((out / "2000620_0" / "meta.json").read_text())
        assert m["kind"] == "photo" and m["pixels"] == [] and m["domain"] == "train" and m["view"]["sky_fraction"] >= 0
        capsys.readouterr()
        assert main(["check", str(out), "--noise-samples", "1"]) == 0
        text = capsys.readouterr().out
        assert "kinds {'photo': 1}" in text and "noise level (b) of 1 photos" in text and "errors: 0" in text

    def test_ood_sample_and_clean_photo(self, renderer, cfg_factory):
        pytest.importorskip("pyoidn")
        from model.synth.generate import render_scene

        s = render_scene(renderer, VAL_OOD_SCENES[0] + 5, cfg_factory(quality="test-clean", photo_only=True))[0]
        m = s["meta"]
        assert (m["domain"], m["sky_model"], m["tone_curve"]) == ("ood", "cie", "filmic")
        assert m["render"]["denoised"] and m["generator_version"] >= "0.4.0"
        assert np.isfinite(s["_linear"]).all() and (s["_linear"] >= 0).all()
