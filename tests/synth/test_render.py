"""The rendered data is right: frames, sun, probes, visibility, overcast, determinism (scalar_rgb, tiny)."""

from __future__ import annotations

import math

import numpy as np
import torch

from model.lighting.panorama import dir_to_pixel, solid_angle
from model.synth import city, sky
from tests.synth.conftest import H, W


def _box_arrays(scene):
    boxes = [b for lst in scene.boxes for b in lst]
    return (np.stack([b[0] for b in boxes]), np.stack([b[1] for b in boxes]), np.stack([b[2] for b in boxes]))


def _slab(C, Hh, R, o, d):
    """Independent oracle: (t_near, t_far) of rays o (N,3) + t d (N,3) against oriented boxes, (N, B)."""
    ol = np.einsum("bji,nbj->nbi", R, o[:, None, :] - C[None])
    dl = np.einsum("bji,nj->nbi", R, d)
    dl = np.where(np.abs(dl) < 1e-12, 1e-12, dl)
    t1 = (-Hh[None] - ol) / dl
    t2 = (Hh[None] - ol) / dl
    tn = np.minimum(t1, t2).max(-1)
    tf = np.maximum(t1, t2).min(-1)
    return tn, tf


def _empty_city():
    sc = city.generate_city(1)
    return city.CityScene([[] for _ in city.SLOTS], sc.materials, [(-5, -5, 5, 5)], [], "empty", 0.0)


def _blob_env(res, el_deg, az_deg, radius_deg=6.0, value=50.0):
    dirs = sky.envmap_directions(*res)
    b = sky.sun_vector(math.radians(el_deg), math.radians(az_deg))
    env = np.full(dirs.shape, 0.05, np.float32)
    env[(dirs @ b) > math.cos(math.radians(radius_deg))] = value
    return env


class TestFrames:
    """Mitsuba's envmap is Y-up, our world Z-up: an asymmetric sky must land where SPEC §2.1 says."""

    def test_envmap_eval_matches_lookup(self, renderer):
        renderer.set_city(_empty_city())
        env = _blob_env(renderer.env_res, 20, 90, 25)
        env *= np.linspace(0.5, 1.5, env.shape[1])[None, :, None]
        renderer.set_lighting(env, [0, 0, 1], [0, 0, 0])
        d = np.random.default_rng(1).standard_normal((300, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        np.testing.assert_allclose(renderer.eval_envmap(d), sky.envmap_lookup(env, d), rtol=1e-3, atol=1e-4)

    def test_emitter_right_lands_at_plus_90(self, renderer):
        renderer.set_city(_empty_city())
        renderer.set_lighting(_blob_env(renderer.env_res, 10, 90, 12), [0, 0, 1], [0, 0, 0])
        pano = renderer.render_probes(np.array([[0.0, 0.0, 1.0]]), 2, 0)[0]
        lum = pano.mean(-1)
        cols = np.nonzero(lum.max(0) > 5)[0]
        rows = np.nonzero(lum.max(1) > 5)[0]
        assert len(cols), "the emitter is missing from the probe"
        az = (cols.mean() + 0.5) / 128 * 360 - 180
        el = 90 - (rows.mean() + 0.5) / 64 * 180
        assert abs(az - 90) < 4 and abs(el - 10) < 4
        assert cols.mean() > 64  # right of the panorama centre

    def test_image_right_is_plus_x(self, renderer):
        from model.synth.camera import Camera, project

        renderer.set_city(_empty_city())
        renderer.set_lighting(_blob_env(renderer.env_res, 10, 15, 5), [0, 0, 1], [0, 0, 0])
        cam = Camera(60.0, 0.0, 1.6, W, H)
        img = renderer.render_image(cam, 2, 0)
        ys, xs = np.nonzero(img.mean(-1) > 5)
        assert len(xs) and xs.mean() > W / 2 and ys.mean() < H / 2
        ex, ey = project(cam, cam.origin + 100 * sky.sun_vector(math.radians(10), math.radians(15)))
        assert abs(xs.mean() + 0.5 - ex) < 2.5 and abs(ys.mean() + 0.5 - ey) < 2.5


class TestSunnySample:
    def test_layout(self, sunny_sample):
        m = sunny_sample["meta"]
        for k in ("sunny", "sun", "camera", "exposure_k", "pixels", "pixel_sun_visible", "pixel_normal", "scene_id",
                  "lighting_id", "seed"):
            assert k in m
        assert sunny_sample["sky"].shape == (32, 128, 3)
        assert len(sunny_sample["locals"]) == len(m["pixels"]) >= 4
        assert all(a.shape == (64, 128, 3) for a in sunny_sample["locals"])
        assert all(a.shape == (64, 128) for a in sunny_sample["masks"])
        assert sunny_sample["visibility"].shape == (H, W)

    def test_sun_is_brightest_sky_pixel(self, sunny_sample):
        m = sunny_sample["meta"]
        sky_ = sunny_sample["sky"]
        r, c = np.unravel_index(sky_.mean(-1).argmax(), sky_.shape[:2])
        s = torch.tensor(m["sun_direction"], dtype=torch.float64)[None]
        er, ec = (int(v) for v in dir_to_pixel(s, 32))
        assert abs(int(r) - er) <= 1 and min(abs(int(c) - ec), 128 - abs(int(c) - ec)) <= 1
        el, az = math.radians(m["sun"]["elevation_deg"]), math.radians(m["sun"]["azimuth_deg"])
        np.testing.assert_allclose(sky.sun_vector(el, az), m["sun_direction"], atol=1e-9)

    def test_exposure(self, sunny_sample):
        from model.synth.generate import luminance

        # image = sRGB(clip(k L)): undo the encoding on the stored 8-bit values; the rule's percentile of k·L is
        # 0.9 * 2**ev (clipped at 1 when the rule over-exposes)
        img = sunny_sample["image"]
        rule = sunny_sample["meta"]["exposure_rule"]
        assert 90 <= rule["percentile"] <= 99.5 and -1 <= rule["ev"] <= 1
        lin = np.where(img <= 0.04045, img / 12.92, ((img + 0.055) / 1.055) ** 2.4)
        q = np.percentile(luminance(lin), rule["percentile"])
        assert abs(q - min(0.9 * 2 ** rule["ev"], 1.0)) < 0.08 * max(1.0, 2 ** rule["ev"])

    def test_probe_sun_energy_and_shadow(self, sunny_sample):
        m = sunny_sample["meta"]
        s = torch.tensor(m["sun_direction"], dtype=torch.float64)[None]
        r, c = (int(v) for v in dir_to_pixel(s, 64))
        om = float(solid_angle(64, dtype=torch.float64)[r, c])
        e = np.array(m["sun_irradiance"])  # k * E_sun
        seen = 0
        for pano, v in zip(sunny_sample["locals"], m["probe_sun_visible"]):
            if v:
                rr, cc = np.unravel_index(pano.mean(-1).argmax(), pano.shape[:2])
                assert (rr, cc) == (r, c)
                nb = np.concatenate([pano[max(r - 1, 0):r + 2, (c - 1) % 128], pano[max(r - 1, 0):r + 2, (c + 1) % 128]])
                excess = (pano[r, c] - np.median(nb, axis=0)) * om
                np.testing.assert_allclose(excess, e, rtol=0.03)
                seen += 1
            else:
                assert pano[r, c].max() < 0.05 * e.max() / om
        assert seen or not any(m["probe_sun_visible"])

    def test_visibility_matches_independent_shadow_rays(self, sunny_sample):
        from model.synth.camera import camera_rays

        m = sunny_sample["meta"]
        cam = sunny_sample["_camera"]
        C, Hh, R = _box_arrays(sunny_sample["_city"])
        ys, xs = np.mgrid[0:H, 0:W]
        d = camera_rays(cam, xs.ravel() + 0.5, ys.ravel() + 0.5)
        o = np.broadcast_to(cam.origin, d.shape)
        tn, tf = _slab(C, Hh, R, o, d)
        hitm = (tf >= np.maximum(tn, 0)) & (tn > 1e-4)
        t = np.where(hitm, tn, np.inf).min(1)
        b = np.where(hitm, tn, np.inf).argmin(1)
        hit = np.isfinite(t)
        p = cam.origin + d * np.where(hit, t, 0)[:, None]
        # normal of the entered face: the local axis with the largest |coordinate| / half extent
        pl = np.einsum("nji,nj->ni", R[b], p - C[b])
        ax = np.abs(pl / Hh[b]).argmax(1)
        n_local = np.zeros_like(pl)
        n_local[np.arange(len(pl)), ax] = np.sign(pl[np.arange(len(pl)), ax])
        n = np.einsum("nij,nj->ni", R[b], n_local)
        sdir = np.array(m["sun_direction"])
        o2 = p + 2e-3 * n
        tn2, tf2 = _slab(C, Hh, R, o2, np.broadcast_to(sdir, o2.shape))
        occ = ((tf2 >= np.maximum(tn2, 0)) & (tf2 > 1e-4)).any(1)
        lit = hit & ((n @ sdir) > 0) & ~occ
        vis = sunny_sample["visibility"].ravel() > 0.5
        assert vis.any() and (~vis[hit]).any(), "test scene needs lit and shadowed pixels"
        agree = np.mean(lit[hit] == vis[hit])
        assert agree > 0.97, f"visibility agrees on only {agree:.3f} of the pixels"
        assert not vis[~hit].any()  # the sky is 0
        assert ((n[vis] @ sdir) > 0).all()  # lit surfaces face the sun
        for nn, v in zip(m["pixel_normal"], m["pixel_sun_visible"]):
            if v:
                assert np.dot(nn, sdir) > 0

    def test_pixels_on_surfaces_and_mixed(self, sunny_sample):
        m = sunny_sample["meta"]
        assert all(0 <= x < W and 0 <= y < H for x, y in m["pixels"])
        assert all(np.isfinite(t) for t in m["pixel_depth_m"])
        for mask in sunny_sample["masks"]:
            assert 0.2 < mask.mean() < 1.0  # ground below, some sky above


def test_probe_in_shadow_has_no_sun(renderer):
    """Open ground vs under a roof: the probe origin's shadow ray decides the splat."""
    from model.synth.generate import probe_labels

    sc = _empty_city()
    sc.boxes[city.SLOT_INDEX["ground"]] = [(np.array([0, 0, -0.5]), np.array([500, 500, 0.5]), np.eye(3))]
    sc.boxes[city.SLOT_INDEX["trim"]] = [(np.array([0, 20, 4.0]), np.array([4, 4, 0.2]), np.eye(3))]
    renderer.set_city(sc)
    s = sky.sun_vector(math.radians(60), math.radians(30))
    env = np.full(sky.envmap_directions(*renderer.env_res).shape, 0.1, np.float32)
    e = np.array([2.0, 1.5, 1.0])
    renderer.set_lighting(env, s, e)
    origins = np.array([[0, -20, 0.1], [0, 20, 0.1]])  # open ground / under the roof
    panos, vis = probe_labels(renderer, origins, s, e, True, 2.0, 2, 0)
    assert vis == [1.0, 0.0]
    r, c = (int(v) for v in dir_to_pixel(torch.tensor(s)[None], 64))
    om = float(solid_angle(64, dtype=torch.float64)[r, c])
    np.testing.assert_allclose((panos[0][r, c] - 0.2) * om, 2.0 * e, rtol=0.01)
    assert panos[1][r, c].max() < 2.0  # the roof, no splat
    assert panos[0].mean(-1).argmax() == r * 128 + c


class TestOvercast:
    def test_no_sun_anywhere(self, overcast_sample):
        m = overcast_sample["meta"]
        assert m["sunny"] is False and m["sun"] is None
        assert not overcast_sample["visibility"].any()
        assert not any(m["pixel_sun_visible"]) and not any(m["probe_sun_visible"])
        assert max(m["sun_irradiance"]) == 0
        sky_ = overcast_sample["sky"]
        assert sky_.max() < 5 * np.median(sky_)  # no spike
        for pano in overcast_sample["locals"]:  # nothing is brighter than the brightest sky without a sun
            assert pano.max() < 1.5 * sky_.max()


def test_same_seed_identical_files(renderer, cfg_factory, tmp_path):
    from model.synth.generate import render_scene, write_sample

    cfg = cfg_factory(condition="clear")
    a = write_sample(render_scene(renderer, 2_000_013, cfg)[0], tmp_path / "a")
    b = write_sample(render_scene(renderer, 2_000_013, cfg)[0], tmp_path / "b")
    names = sorted(p.name for p in a.iterdir())
    assert names == sorted(p.name for p in b.iterdir())
    for f in names:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
