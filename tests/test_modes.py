"""model/modes.py: the quality modes run the facade's computation (exactly for `best`), compute only what is asked,
cache per image, share the weights of the model they view, and fall back cleanly (SH add-on missing, torch.compile
failing)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from model import LightingModel
from model.modes import DEFAULT_MODE, MODES, RENDER_BATCH, WINDOW_MAX_PIXELS, QualityMode, _MaybeCompiled

XY = torch.tensor([[-0.5, -0.5], [319.5, 239.5], [160.3, 120.7], [33.0, 200.0]])


@pytest.fixture(scope="module")
def ref(tiny_model, tiny_image):
    return tiny_model.estimate(tiny_image, XY)


@pytest.fixture(scope="module", params=list(MODES))
def runner(request, tiny_model):
    return tiny_model.with_mode(request.param)


class TestModes:
    def test_table(self):
        assert list(MODES) == ["fast", "balanced", "best"] and DEFAULT_MODE in MODES
        for m in MODES.values():
            assert m.description and m.to_dict()["name"] == m.name

    def test_exception(self):
        with pytest.raises(ValueError):
            QualityMode("x", "d", visibility="nope")
        with pytest.raises(ValueError):
            QualityMode("x", "d", input_size=(10, 10))
        with pytest.raises(ValueError):
            QualityMode("x", "d", precision="fp8")

    def test_smoke(self, runner, tiny_image):
        out = runner.estimate(tiny_image, XY)
        assert out["P_local"].shape == (2, 4, 3, 64, 128) and torch.isfinite(out["P_local"]).all()
        assert out["dome"].P_global.shape == (2, 3, 32, 128)
        ident = runner.identity
        assert ident["quality"] == runner.mode.name and ident["precision"] in ("fp32", "bf16")
        assert ident["local_decoder"] == "renderer"  # no add-on for a random model
        assert isinstance(runner, LightingModel) and runner.preset == "tiny" and runner.mode is MODES[runner.mode.name]

    def test_a_mode_is_a_view_sharing_the_weights(self, tiny_model):
        views = [tiny_model.with_mode(n) for n in MODES]
        assert tiny_model.mode is None and [v.mode.name for v in views] == list(MODES)
        base = dict(tiny_model.named_parameters())
        for v in views:
            assert v is not tiny_model and v.estimator is tiny_model.estimator
            got = dict(v.named_parameters())
            assert got.keys() == base.keys() and all(got[k].data_ptr() == base[k].data_ptr() for k in base)
        back = views[0].with_mode(None)
        assert back.mode is None and back.identity == tiny_model.identity and "quality" not in back.identity
        with pytest.raises(ValueError, match="mode must be one of"):
            tiny_model.with_mode("standard")

    def test_load_in_a_mode(self, tiny_model, tmp_path, tiny_image):
        path = tmp_path / "tiny.pt"
        tiny_model.save(path)
        m = LightingModel.load(path, mode="best")
        assert m.mode.name == "best" and m.identity["quality"] == "best" and m.path == path
        assert LightingModel.load(path).mode is None
        want = tiny_model.with_mode("best").estimate(tiny_image, XY)
        torch.testing.assert_close(m.estimate(tiny_image, XY)["P_local"], want["P_local"])

    def test_best_is_the_facade(self, tiny_model, tiny_image, ref):
        """best without its mirror averaging of the sun is exactly the facade."""
        r = tiny_model.with_mode(dataclasses.replace(MODES["best"], sun_mirror=False))
        if r.precision != "fp32":
            pytest.skip("bf16 machine")
        out = r.estimate(tiny_image, XY)
        torch.testing.assert_close(out["dome"].P_global, ref["dome"].P_global)
        torch.testing.assert_close(out["P_local"], ref["P_local"], rtol=1e-4, atol=1e-4)
        assert out["local"].visibility_class == ref["local"].visibility_class
        torch.testing.assert_close(out["local"].sun_visibility, ref["local"].sun_visibility, rtol=0, atol=1e-5)

    def test_render_batches_equal_one_call(self, tiny_model, tiny_image):
        g = torch.Generator().manual_seed(5)
        xy = torch.rand(RENDER_BATCH * 2 + 1, 2, generator=g) * torch.tensor([319.0, 239.0])
        r = tiny_model.with_mode(dataclasses.replace(MODES["best"], precision="fp32", sun_mirror=False))
        P, P_ref = r.estimate(tiny_image, xy)["P_local"], tiny_model.estimate(tiny_image, xy)["P_local"]
        torch.testing.assert_close(P, P_ref, rtol=1e-4, atol=1e-4)

    def test_balanced_close_to_best(self, tiny_model, tiny_image, ref):
        r = tiny_model.with_mode("balanced")
        f = r.encode(tiny_image)
        loc = r.local_lighting(f, XY)
        assert f.M_vis is None and ("vis_windows", "pixels") in f.extras  # no full map computed
        torch.testing.assert_close(loc.sun_visibility, ref["local"].sun_visibility, rtol=0, atol=0.02)
        torch.testing.assert_close(loc.z_local, ref["local"].z_local)

    def test_many_pixels_use_the_map(self, tiny_model, tiny_image):
        r = tiny_model.with_mode("balanced")
        f = r.encode(tiny_image[:1])
        xy = torch.rand(WINDOW_MAX_PIXELS["pixels"] + 1, 2) * torch.tensor([319.0, 239.0])
        r.local_lighting(f, xy)
        assert f.M_vis is not None

    def test_global_only_skips_local(self, tiny_model, tiny_image):
        r = tiny_model.with_mode("fast")
        f = r.encode(tiny_image)
        r.global_lighting(f)
        assert f.F_local is None and f.M_vis is None and not f.extras

    @pytest.mark.parametrize("backbone", ["sold", "effnet_lite0"])
    def test_low_input_size(self, backbone, tiny_image):
        m = LightingModel.build("tiny", estimator={"backbone": backbone})
        r = m.with_mode(dataclasses.replace(MODES["fast"], input_size=(120, 160)))
        f = r.encode(tiny_image)
        assert f.F_global.shape[-2:] == (30, 40) and f.image.shape[-2:] == (240, 320)
        out = r.estimate(tiny_image, XY)
        assert torch.isfinite(out["P_local"]).all()

    def test_bf16_runs(self, tiny_model, tiny_image):
        r = tiny_model.with_mode(dataclasses.replace(MODES["balanced"], precision="bf16"))
        out = r.estimate(tiny_image[:1], XY[:2])
        assert r.precision == "bf16" and torch.isfinite(out["P_local"]).all()

    def test_input_errors(self, runner, tiny_image):
        from model.errors import InputError, ShapeError

        with pytest.raises(ShapeError):
            runner.encode(torch.rand(1, 3, 100, 100))
        f = runner.encode(tiny_image[:1])
        with pytest.raises(InputError):
            runner.local_lighting(f, torch.tensor([[float("nan"), 1.0]]))


class TestCompileFallback:
    def test_failing_compile_runs_eagerly(self, monkeypatch):
        def broken_compile(fn, **kw):
            def run(*a):
                raise RuntimeError("no compiler here")
            return run

        monkeypatch.setattr(torch, "compile", broken_compile)
        f = _MaybeCompiled(lambda x: x + 1, True, "add")
        assert f(torch.tensor(1.0)) == 2 and "no compiler" in f.failed
        assert f(torch.tensor(2.0)) == 3  # stays eager

    def test_compiled_mode_identity(self, tiny_model, monkeypatch):
        monkeypatch.setattr(torch, "compile", lambda fn, **kw: (_ for _ in ()).throw(RuntimeError("unsupported")))
        r = tiny_model.with_mode(dataclasses.replace(MODES["best"], compile=True))
        out = r.estimate(torch.rand(1, 3, 240, 320), XY[:3])
        assert torch.isfinite(out["P_local"]).all() and r.identity["compiled"]["failed"]


class TestSunMirror:
    """best averages the sun distribution with the mirrored photo's, mirrored back."""

    def test_is_the_mean_with_the_mirrored_photo(self, tiny_model, tiny_image):
        assert MODES["best"].sun_mirror and not MODES["balanced"].sun_mirror and not MODES["fast"].sun_mirror
        r = tiny_model.with_mode(dataclasses.replace(MODES["best"], precision="fp32"))
        g = r.global_lighting(r.encode(tiny_image))
        plain = tiny_model.global_lighting(tiny_model.encode(tiny_image))
        flipped = tiny_model.global_lighting(tiny_model.encode(tiny_image.flip(-1))).sun_probs
        # mirror back by hand: column j of each elevation band <- column 31 - j
        back = torch.cat([flipped[:, :256].view(-1, 8, 32).flip(-1).reshape(-1, 256), flipped[:, 256:]], 1)
        torch.testing.assert_close(g.sun_probs, 0.5 * (plain.sun_probs + back), rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(g.z_sky, plain.z_sky)  # codes are the photo's own
        torch.testing.assert_close(g.z_sun, plain.z_sun)
        torch.testing.assert_close(g.sun_probs.sum(1), torch.ones(g.sun_probs.shape[0]))
        assert torch.equal(g.has_sun, g.no_sun_prob < 0.5)

    def test_mirror_equivariant(self, tiny_model, tiny_image):
        """The mirrored photo gets the mirrored sun: same elevation, negated azimuth (the plain path has no such
        guarantee)."""
        r = tiny_model.with_mode(dataclasses.replace(MODES["best"], precision="fp32"))
        a = r.global_lighting(r.encode(tiny_image))
        b = r.global_lighting(r.encode(tiny_image.flip(-1)))
        torch.testing.assert_close(b.sun_el, a.sun_el, rtol=0, atol=1e-5)
        torch.testing.assert_close(b.sun_dir * torch.tensor([-1.0, 1.0, 1.0]), a.sun_dir, rtol=0, atol=1e-5)
        torch.testing.assert_close(b.no_sun_prob, a.no_sun_prob, rtol=0, atol=1e-6)

    def test_cached_and_second_pass_only_once(self, tiny_model, tiny_image):
        r = tiny_model.with_mode(dataclasses.replace(MODES["best"], precision="fp32"))
        f = r.encode(tiny_image[:1])
        calls = []
        orig = r._features
        r._features = lambda x: calls.append(1) or orig(x)
        g = r.global_lighting(f)
        assert r.global_lighting(f) is g and len(calls) == 1


class TestRenderBatch:
    """Pixels per renderer call follow the renderer's width (measured: the shipped width gains from batches of 4,
    the paper width loses, its activations leaving the caches)."""

    @pytest.mark.parametrize("preset,want", [("small", 4), ("paper", 2)])
    def test_batch_size_by_width(self, preset, want):
        from model.config import get_config
        from model.modes import render_batch_size
        from model.nets.local_ae import LocalRenderer

        r = LocalRenderer(get_config(preset).local_ae, device="meta")
        assert render_batch_size(r) == want

    def test_runner_uses_it_and_batches_stay_exact(self, tiny_model, tiny_image, monkeypatch):
        import model.modes as modes

        r = tiny_model.with_mode(dataclasses.replace(MODES["best"], precision="fp32", sun_mirror=False))
        assert r.render_batch == modes.render_batch_size(tiny_model.appearance_renderer)
        assert tiny_model.render_batch is None  # the reference path: one batch
        r._mode.render_batch = 2
        calls = []
        h = tiny_model.appearance_renderer.register_forward_pre_hook(lambda mod, args: calls.append(args[0].shape[0]))
        try:
            xy = torch.rand(5, 2, generator=torch.Generator().manual_seed(1)) * torch.tensor([319.0, 239.0])
            P = r.estimate(tiny_image, xy)["P_local"]
        finally:
            h.remove()
        assert calls[:3] == [2, 2, 1] and max(calls) == 2  # (one call per panorama set the request needs)
        torch.testing.assert_close(P, tiny_model.estimate(tiny_image, xy)["P_local"], rtol=1e-3, atol=1e-4)

    def test_compiled_path_pads_to_the_batch_not_past_it(self, tiny_model, tiny_image, monkeypatch):
        # torch.compile refused: the compiled path runs eagerly, with the padding it would compile for
        monkeypatch.setattr(torch, "compile", lambda fn, **kw: (_ for _ in ()).throw(RuntimeError("unsupported")))
        r = tiny_model.with_mode(dataclasses.replace(MODES["best"], precision="fp32", sun_mirror=False, compile=True))
        r._mode.render_batch = 2
        seen = []
        h = tiny_model.appearance_renderer.register_forward_pre_hook(lambda mod, args: seen.append(args[0].shape[0]))
        try:
            xy = torch.rand(5, 2, generator=torch.Generator().manual_seed(2)) * torch.tensor([319.0, 239.0])
            P = r.estimate(tiny_image, xy)["P_local"]
        finally:
            h.remove()
        assert seen[:3] == [2, 2, 1] and max(seen) == 2  # a pair stays a pair (it was padded to 4)
        torch.testing.assert_close(P, tiny_model.estimate(tiny_image, xy)["P_local"], rtol=1e-3, atol=1e-4)
