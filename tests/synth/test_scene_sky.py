"""Pure-numpy parts of the generator: city template, camera model, sky parameters and composition."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from model.synth import camera, city, sky


@functools.lru_cache(maxsize=None)
def _city(seed: int) -> city.CityScene:
    return city.generate_city(seed)


class TestCity:
    def test_deterministic(self):
        a, b = city.generate_city(7), city.generate_city(7)
        assert a.layout == b.layout and a.count() == b.count()
        for la, lb in zip(a.boxes, b.boxes):
            for (c1, h1, r1), (c2, h2, r2) in zip(la, lb):
                np.testing.assert_array_equal(c1, c2)
                np.testing.assert_array_equal(h1, h2)
        for ma, mb in zip(a.materials, b.materials):
            np.testing.assert_array_equal(ma.color, mb.color)

    def test_template_fixed_size(self):
        for seed in range(3):
            sc = _city(seed)
            for i, spec in enumerate(city.SLOTS):
                assert len(sc.boxes[i]) <= spec.capacity
                pos, uv, faces = city.slot_mesh(i, sc.boxes[i], sc.materials[i])
                assert pos.shape == (24 * spec.capacity, 3) and faces.shape == (12 * spec.capacity, 3)
                assert np.isfinite(pos).all() and np.isfinite(uv).all()
                assert sc.materials[i].color.shape == (spec.tex_res, spec.tex_res, 3)
                assert 0 <= sc.materials[i].color.min() and sc.materials[i].color.max() <= 1

    def test_variety(self):
        layouts = {_city(s).layout for s in range(12)}
        cats = {m.category for s in range(6) for m in _city(s).materials}
        assert layouts == {"street", "crossing", "square"}
        assert {"bricks", "concrete", "pavement", "grass"} <= cats

    def test_box_faces_point_outward(self):
        c = np.zeros((1, 3))
        h = np.array([[1.0, 2.0, 3.0]])
        w, _ = city.box_meshes(c, h, np.eye(3)[None])
        v = w[0]
        for f in range(6):
            a, b, cc = v[city._TRIS[f]]
            n = np.cross(b - a, cc - a)
            centre = v[4 * f:4 * f + 4].mean(0)
            assert n @ centre > 0  # counter-clockwise seen from outside -> outward normal

    def test_to_camera_frame_heading(self):
        sc = _city(3)
        heading = 0.7
        moved = city.to_camera_frame(sc, (5.0, -2.0), heading)
        # a point 10 m ahead of the camera along its heading lands on +y
        c0 = sc.boxes[0][0][0]
        R = city._rz(math.pi / 2 - heading)
        ahead = R @ (np.array([5 + 10 * math.cos(heading), -2 + 10 * math.sin(heading), 0]) - [5, -2, 0])
        np.testing.assert_allclose(ahead, [0, 10, 0], atol=1e-9)
        np.testing.assert_allclose(moved.boxes[0][0][0], R @ (c0 - [5, -2, 0]))


class TestCamera:
    def test_ranges(self):
        for s in range(50):
            cam = camera.sample_camera(_city(s % 3), s)
            assert 40 <= cam.fov_h_deg <= 90 and 1.2 <= cam.height_m <= 2.2 and -20 <= cam.pitch_deg <= 25
            assert -5 <= cam.roll_deg <= 5

    def test_rays_and_projection(self):
        cam = camera.Camera(60.0, -8.0, 1.6)
        xs = np.array([0.5, 159.5, 300.25])
        ys = np.array([0.5, 119.5, 200.0])
        d = camera.camera_rays(cam, xs, ys)
        back = camera.project(cam, cam.origin + 7.0 * d)
        np.testing.assert_allclose(back, np.stack([xs, ys], -1), atol=1e-6)
        centre = camera.camera_rays(cam, np.array([160.0]), np.array([120.0]))[0]
        np.testing.assert_allclose(centre, cam.basis()[1], atol=1e-12)
        right = camera.camera_rays(cam, np.array([319.0]), np.array([120.0]))[0]
        assert right[0] > 0.4  # x grows to the camera's right (+x)
        top = camera.camera_rays(cam, np.array([160.0]), np.array([0.0]))[0]
        assert top[2] > centre[2]  # y down: row 0 looks higher


class TestSky:
    def test_condition_mix_and_elevations(self):
        ps = [sky.sample_sky(s, 0) for s in range(3000)]
        frac = {c: np.mean([p.condition == c for p in ps]) for c in sky.CONDITIONS}
        assert abs(frac["overcast"] - 0.15) < 0.03 and abs(frac["clear"] - 0.60) < 0.04
        el = np.degrees([p.sun_el for p in ps])
        assert el.min() >= 2.0 and el.max() <= 88.0 and el.min() < 5 and el.max() > 80
        az = np.degrees([p.sun_az for p in ps])
        assert az.min() < -170 and az.max() > 170

    def test_lightings_differ(self):
        a, b = sky.sample_sky(5, 0), sky.sample_sky(5, 1)
        assert (a.sun_el, a.sun_az) != (b.sun_el, b.sun_az)
        assert sky.sample_sky(5, 0) == a

    def _fake_hw(self, dirs, s):
        cos_g = (dirs * s).sum(-1)
        z = np.clip(dirs[..., 2], 0, 1)
        lum = 0.1 + 0.05 * (1 - z) + 0.3 * np.exp(-np.arccos(np.clip(cos_g, -1, 1)) / 0.3)
        rgb = lum[..., None] * np.array([0.7, 0.9, 1.3])
        rgb[dirs[..., 2] <= 0] = 0
        return rgb

    @pytest.mark.parametrize("cond", ["clear", "partly", "overcast"])
    def test_compose(self, cond):
        dirs = sky.envmap_directions(64, 128)
        for seed in range(4):
            p = sky.sample_sky(seed, 0, cond)
            s = sky.sun_vector(p.sun_el, p.sun_az)
            out = sky.compose(p, dirs, self._fake_hw(dirs, s), np.array([1.5, 1.2, 0.9]))
            env = out["env"]
            assert env.shape == (64, 128, 3) and np.isfinite(env).all() and env.min() >= 0
            if cond == "overcast":
                assert not out["sunny"] and not out["sun_irradiance"].any()
            if cond == "clear":
                assert out["sunny"] and out["sun_transmittance"] >= 0.6
            if out["sunny"]:
                assert out["sun_irradiance"].min() > 0

    def test_compose_clips_negative_model_rgb(self):
        # near the horizon the Hosek-Wilkie sun's RGB has a negative blue (seen in 4 of 1,324 rendered samples,
        # suns at 2.2 deg); the composed sky and the sun light must stay >= 0
        dirs = sky.envmap_directions(64, 128)
        p = sky.sample_sky(3, 0, "clear")
        s = sky.sun_vector(p.sun_el, p.sun_az)
        hw = self._fake_hw(dirs, s)
        hw[10, 5] = [2.0, 1.0, -0.5]
        out = sky.compose(p, dirs, hw, np.array([25841.0, 8046.0, -41.8]))
        assert out["sunny"] and out["sun_irradiance"].min() == 0 and out["sun_irradiance"][0] > 0
        assert out["env"].min() >= 0

    def test_envmap_lookup_texel_centres(self):
        env = np.random.default_rng(0).random((16, 32, 3)).astype(np.float32)
        d = sky.envmap_directions(16, 32)
        np.testing.assert_allclose(sky.envmap_lookup(env, d[1:-1]), env[1:-1], atol=1e-5)

    def test_envmap_directions_spec_azimuth(self):
        d = sky.envmap_directions(9, 8)  # column c at az = 2 pi (c + 0.5) / 8, row 4 = horizon
        az = np.degrees(np.arctan2(d[4, :, 0], d[4, :, 1])) % 360
        np.testing.assert_allclose(az, (np.arange(8) + 0.5) * 45, atol=1e-9)
        np.testing.assert_allclose(d[0, 0], [0, 0, 1], atol=1e-12)

    def test_dome_of_constant_sky(self):
        env = np.full((32, 64, 3), 0.25, np.float32)
        dm = sky.dome(env, ss=2)
        assert dm.shape == (32, 128, 3)
        np.testing.assert_allclose(dm, 0.25, rtol=1e-5)

    def test_preetham_finite(self):
        dirs = sky.envmap_directions(32, 64)
        for el in (2, 30, 85):
            s = sky.sun_vector(math.radians(el), 0.3)
            for T in (2.0, 6.0):
                v = sky.preetham(dirs, s, T)
                assert np.isfinite(v).all() and v.min() >= 0 and v.max() > 0


class TestQualityPresets:
    def test_default_follows_the_machine_class(self, monkeypatch):
        from model.synth import render

        for cls in ("avx512", "avx2"):
            monkeypatch.setattr(render, "machine_class", lambda c=cls: c)
            assert render.get_quality("default") == render.DEFAULT_BY_MACHINE[cls]
        # every class keeps the indirect bounce (depth >= 3) that lights the shadows: a class may render fewer
        # paths (noise) but never a biased image, so data from both classes can be trained on together
        for q in render.DEFAULT_BY_MACHINE.values():
            assert q.max_depth >= 3 and q.probe_spp >= q.image_spp

    def test_named_presets_and_refusal(self):
        from model.synth import render

        assert render.get_quality("standard") == render.Quality(16, 32, 3)
        assert render.get_quality(render.QUALITIES["test"]) is render.QUALITIES["test"]
        assert set(render.QUALITY_NAMES) == {"default", *render.QUALITIES}
        with pytest.raises(ValueError, match="unknown quality"):
            render.get_quality("ultra")
