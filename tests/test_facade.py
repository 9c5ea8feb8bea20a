"""The facade LightingModel (SPEC §1, §6) on the `tiny` preset with random weights.

Random weights say nothing about accuracy; these tests pin shapes, finiteness, the composition rules, the
sun-visibility rule, caching, determinism, files and input errors.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from model import LightingModel
from model.errors import CheckpointError, InputError, ShapeError
from model.lighting.frame import dir_to_elaz, elaz_to_dir
from model.lighting.panorama import solid_angle
from model.lighting.sun import NO_SUN, sun_mask
from model.lighting.tonemap import inverse_tonemap

CORNERS = torch.tensor([[-0.5, -0.5], [319.5, -0.5], [-0.5, 239.5], [319.5, 239.5]])
"""The four corners of the 320x240 net grid (SPEC §2.4: valid range -0.5 .. W - 0.5)."""
CLASSES = {"lit", "shadowed", "uncertain"}


def _pixels(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 2, generator=g) * torch.tensor([320.0, 240.0]) - 0.5


def _sun(el_deg: float, az_deg: float) -> torch.Tensor:
    return elaz_to_dir(torch.tensor(math.radians(el_deg)), torch.tensor(math.radians(az_deg)))


def _codes(B: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, 16, generator=g), torch.randn(B, 45, generator=g)


def _finite(*xs):
    return all(bool(torch.isfinite(x).all()) for x in xs)


@pytest.fixture(scope="module")
def image1(tiny_image):
    return tiny_image[:1]


@pytest.fixture(scope="module")
def feats2(tiny_model, tiny_image):
    return tiny_model.encode(tiny_image)


@pytest.fixture(scope="module")
def feats1(tiny_model, image1):
    return tiny_model.encode(image1)


@pytest.fixture(params=[1, 2], ids=["B1", "B2"])
def feats(request, feats1, feats2):
    return feats1 if request.param == 1 else feats2


XY5 = torch.cat([CORNERS, torch.tensor([[160.3, 120.7]])])
"""Five pixels: the four grid corners and one inside."""


@pytest.fixture(scope="module")
def est2(tiny_model, tiny_image):
    """estimate() of the two test images at XY5 (shared: B = 2, N = 5)."""
    return tiny_model.estimate(tiny_image, XY5)


@pytest.fixture(scope="module")
def render_case(tiny_model):
    """Three pixels' codes and suns (one near the +-180 deg seam), rendered with the sun on, off and mixed."""
    N = 3
    z_sky, z_sun = _codes(N)
    z_local = torch.randn(N, 64, generator=torch.Generator().manual_seed(3))
    s = torch.stack([_sun(35.0, -40.0), _sun(60.0, 100.0), _sun(20.0, 179.0)])
    dome = tiny_model.decode_dome(z_sky, z_sun, s)
    on, M_sil = tiny_model.render_local(z_local, z_sky, z_sun, s, dome=dome)
    off, M_sil_off = tiny_model.render_local(z_local, z_sky, z_sun, s, sun_on=torch.zeros(N, dtype=torch.bool),
                                             dome=dome)
    mixed, _ = tiny_model.render_local(z_local, z_sky, z_sun, s, sun_on=torch.tensor([True, False, True]), dome=dome)
    return dict(N=N, z_sky=z_sky, z_sun=z_sun, z_local=z_local, s=s, dome=dome, on=on, off=off, mixed=mixed,
                M_sil=M_sil, M_sil_off=M_sil_off)


class TestBuild:
    def test_smoke(self, tiny_model):
        assert tiny_model.preset == "tiny"
        assert tiny_model.identity["random_weights"] is True and tiny_model.identity["preset"] == "tiny"
        assert not tiny_model.training
        assert all(not p.requires_grad for p in tiny_model.parameters())
        assert tiny_model.device == torch.device("cpu")

    def test_deterministic(self):
        from model.facade import LightingModel

        a = LightingModel.build("tiny", seed=3).state_dicts()
        b = LightingModel.build("tiny", seed=3).state_dicts()
        c = LightingModel.build("tiny", seed=4).state_dicts()
        for name in a:
            assert all(torch.equal(a[name][k], b[name][k]) for k in a[name]), name
        assert any(not torch.equal(a[n][k], c[n][k]) for n in a for k in a[n] if a[n][k].is_floating_point())

    def test_exception(self):
        from model.facade import LightingModel

        with pytest.raises(ValueError, match="tiny"):
            LightingModel.build("huge")


class TestSaveLoad:
    def test_smoke(self, tiny_checkpoint):
        from model.facade import LightingModel

        m = LightingModel.load(tiny_checkpoint)
        assert m.preset == "tiny" and m.sha256 and len(m.sha256) == 64
        assert not m.training and all(not p.requires_grad for p in m.parameters())

    def test_identical_outputs(self, tiny_model, tiny_checkpoint, tiny_image, est2):
        from model.facade import LightingModel

        m = LightingModel.load(tiny_checkpoint)
        a, b = est2, m.estimate(tiny_image, XY5)
        for key in ("P_local", "M_sil"):
            assert torch.equal(a[key], b[key]), key
        for key in ("z_sky", "z_sun", "sun_probs", "sun_dir"):
            assert torch.equal(getattr(a["global"], key), getattr(b["global"], key)), key
        assert torch.equal(a["dome"].P_global, b["dome"].P_global)
        assert torch.equal(a["local"].z_local, b["local"].z_local)
        assert torch.equal(tiny_model.visibility(a["features"]), m.visibility(b["features"]))

    def test_fp16_parts_are_smaller_and_load_as_float32(self, tiny_model, tmp_path):
        from model.checkpoint import load_checkpoint
        from model.facade import LightingModel

        full, half = tmp_path / "full.pt", tmp_path / "half.pt"
        tiny_model.save(full)
        tiny_model.save(half, fp16_parts=("visibility_head", "sky_code_head"))
        assert half.stat().st_size < full.stat().st_size
        ck = load_checkpoint(half)
        assert ck["meta"]["stored_fp16"] == ["visibility_head", "sky_code_head"]
        assert {v.dtype for v in ck["state_dicts"]["visibility_head"].values()} == {torch.float16}
        assert {v.dtype for v in ck["state_dicts"]["sun_code_head"].values()} == {torch.float32}
        m = LightingModel.load(half)
        assert all(p.dtype == torch.float32 for p in m.parameters())
        a = tiny_model.estimator.visibility_head.state_dict()
        b = m.estimator.visibility_head.state_dict()
        for k in a:  # float16 rounding only
            torch.testing.assert_close(b[k], a[k], rtol=1e-3, atol=1e-4)
        with pytest.raises(ValueError, match="unknown networks"):
            tiny_model.save(tmp_path / "x.pt", fp16_parts=("no_such_head",))

    def test_meta(self, tiny_model, tmp_path):
        from model import __version__
        from model.facade import LightingModel

        tiny_model.save(tmp_path / "m.pt", meta={"steps": 12, "metrics": {"mae": 0.5}})
        m = LightingModel.load(tmp_path / "m.pt")
        assert m.meta["steps"] == 12 and m.meta["metrics"] == {"mae": 0.5} and m.meta["version"] == __version__
        assert "steps" not in tiny_model.meta  # saving does not modify the model
        assert m.card["config"]["name"] == "tiny"

    def test_weights_only(self, tiny_checkpoint):
        obj = torch.load(tiny_checkpoint, weights_only=True)
        assert obj["format"] == "urbanlight-checkpoint"

    def test_default_weights(self):
        from model.facade import DEFAULT_WEIGHTS, LightingModel

        if DEFAULT_WEIGHTS.is_file():
            assert LightingModel.load().preset
        else:
            with pytest.raises(CheckpointError, match="no such checkpoint"):
                LightingModel.load()

    def test_exception(self, tmp_path):
        from model.facade import LightingModel

        with pytest.raises(CheckpointError):
            LightingModel.load(tmp_path / "nothing.pt")


class TestEncode:
    def test_smoke(self, feats1):
        assert feats1.image.shape == (1, 3, 240, 320)
        assert feats1.F_global.shape[0] == 1 and feats1.F_global.shape[-2:] == (30, 40)

    def test_cardinality(self, tiny_model, feats):
        B = feats.image.shape[0]
        C = tiny_model.cfg.estimator.channels(512)
        assert feats.F_global.shape == (B, C, 30, 40)  # SPEC §1: 512x30x40 at full width
        assert _finite(feats.F_global)

    def test_unbatched_clamped_deterministic(self, tiny_model, image1, feats1):
        """(3, 240, 320) is one image; values outside [0, 1] are clamped; eval mode is bit-for-bit repeatable."""
        x = image1[0].clone()
        x[x == 1.0] = 5.0  # the saturated patch, pushed beyond white
        x[x == 0.0] = -3.0
        assert (x > 1).any() and (x < 0).any()
        f = tiny_model.encode(x)
        assert f.image.shape == (1, 3, 240, 320)
        assert torch.equal(f.F_global, feats1.F_global)
        assert torch.equal(tiny_model.global_lighting(f).sun_probs, tiny_model.global_lighting(feats1).sun_probs)

    @pytest.mark.parametrize("shape", [(1, 3, 240, 321), (1, 1, 240, 320), (1, 4, 240, 320), (3, 320, 240),
                                       (240, 320), (1, 1, 3, 240, 320)])
    def test_exception_shape(self, tiny_model, shape):
        with pytest.raises(ShapeError, match="image"):
            tiny_model.encode(torch.rand(shape))

    @pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
    def test_exception_not_finite(self, tiny_model, image1, bad):
        x = image1.clone()
        x[0, 1, 100, 100] = bad
        with pytest.raises(InputError, match="image"):
            tiny_model.encode(x)


class TestGlobalLighting:
    def test_smoke(self, tiny_model, feats1):
        g = tiny_model.global_lighting(feats1)
        assert g.z_sky.shape == (1, 16)

    def test_cardinality(self, tiny_model, feats):
        B = feats.image.shape[0]
        g = tiny_model.global_lighting(feats)
        assert g.z_sky.shape == (B, 16) and g.z_sun.shape == (B, 45) and g.sun_probs.shape == (B, 257)
        assert g.no_sun_prob.shape == g.has_sun.shape == g.sun_el.shape == g.sun_az.shape == (B,)
        assert g.sun_dir.shape == (B, 3) and g.has_sun.dtype == torch.bool
        assert _finite(g.z_sky, g.z_sun, g.sun_probs, g.no_sun_prob, g.sun_dir, g.sun_el, g.sun_az)

    def test_convention_distribution(self, tiny_model, feats):
        g = tiny_model.global_lighting(feats)
        torch.testing.assert_close(g.sun_probs.sum(1), torch.ones(g.sun_probs.shape[0]))
        assert (g.sun_probs >= 0).all()
        torch.testing.assert_close(g.no_sun_prob, g.sun_probs[:, NO_SUN])
        assert torch.equal(g.has_sun, g.no_sun_prob < 0.5)

    def test_convention_sun_direction(self, tiny_model, feats):
        """Unit vector toward the sun, consistent with (el, az); az in (-pi, pi]; the normalised mean of the cell
        centres under the reported distribution (recomputed here from the cell grid, not by the library)."""
        g = tiny_model.global_lighting(feats)
        torch.testing.assert_close(g.sun_dir.norm(dim=1), torch.ones(len(g.sun_dir)))
        torch.testing.assert_close(elaz_to_dir(g.sun_el, g.sun_az), g.sun_dir, atol=1e-5, rtol=0)
        assert ((g.sun_az > -math.pi) & (g.sun_az <= math.pi)).all()
        assert (g.sun_el >= 0).all()  # every cell is on the dome
        k = torch.arange(256)
        c_el = math.pi / 2 - (torch.div(k, 32, rounding_mode="floor") + 0.5) * math.pi / 16
        c_az = -math.pi + (k % 32 + 0.5) * math.pi / 16
        mean = g.sun_probs[:, :256].double() @ elaz_to_dir(c_el, c_az).double()
        torch.testing.assert_close(g.sun_dir.double(), mean / mean.norm(dim=1, keepdim=True), atol=1e-5, rtol=0)

    def test_batch_independent(self, tiny_model, feats1, feats2):
        g1, g2 = tiny_model.global_lighting(feats1), tiny_model.global_lighting(feats2)
        torch.testing.assert_close(g2.z_sky[:1], g1.z_sky, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(g2.sun_probs[:1], g1.sun_probs, atol=1e-6, rtol=1e-4)

    def test_cached(self, tiny_model, feats1):
        assert tiny_model.global_lighting(feats1) is tiny_model.global_lighting(feats1)

    def test_top_k(self, tiny_model, feats2):
        top = tiny_model.global_lighting(feats2).top_k(3)
        assert len(top) == 2 and all(len(t) == 3 for t in top)
        for t in top:
            ps = [p for _, _, p in t]
            assert ps == sorted(ps, reverse=True) and all(0 <= p <= 1 for p in ps)
            assert all(0 < el < math.pi / 2 and -math.pi < az < math.pi for el, az, _ in t)


class TestVisibility:
    def test_cardinality(self, tiny_model, feats):
        B = feats.image.shape[0]
        M = tiny_model.visibility(feats)
        assert M.shape == (B, 1, 240, 320) and M.dtype == torch.float32
        assert _finite(M) and (M >= 0).all() and (M <= 1).all()

    def test_cached(self, tiny_model, feats1):
        assert tiny_model.visibility(feats1) is tiny_model.visibility(feats1)


class TestLocalLighting:
    @pytest.mark.parametrize("N", [0, 1, 5])
    def test_cardinality(self, tiny_model, feats, N):
        B = feats.image.shape[0]
        loc = tiny_model.local_lighting(feats, _pixels(N))
        assert loc.z_local.shape == (B, N, 64) and loc.sun_visibility.shape == (B, N)
        assert loc.xy_net.shape == (B, N, 2)
        assert len(loc.visibility_class) == B and all(len(r) == N for r in loc.visibility_class)
        assert all(c in CLASSES for r in loc.visibility_class for c in r)
        assert loc.sun_on.shape == (B, N) and loc.sun_on.dtype == torch.bool
        assert _finite(loc.z_local, loc.sun_visibility)
        assert (loc.sun_visibility >= 0).all() and (loc.sun_visibility <= 1).all()

    def test_corners(self, tiny_model, feats2):
        loc = tiny_model.local_lighting(feats2, CORNERS)
        assert loc.z_local.shape == (2, 4, 64) and _finite(loc.z_local, loc.sun_visibility)

    def test_batched_pixels(self, tiny_model, feats2):
        """(N, 2) is shared by every image; (B, N, 2) gives each image its own pixels."""
        xy = _pixels(3)
        a = tiny_model.local_lighting(feats2, xy)
        b = tiny_model.local_lighting(feats2, xy[None].expand(2, 3, 2))
        torch.testing.assert_close(a.z_local, b.z_local)
        per = torch.stack([_pixels(3, seed=1), _pixels(3, seed=2)])
        c = tiny_model.local_lighting(feats2, per)
        d = tiny_model.local_lighting(feats2, per[1])
        torch.testing.assert_close(c.z_local[1], d.z_local[1])

    def test_pixels_independent(self, tiny_model, feats1):
        """Each pixel's code depends only on its position (vectorised gather, no cross-talk)."""
        xy = torch.cat([CORNERS, _pixels(3)])
        all_ = tiny_model.local_lighting(feats1, xy).z_local
        for i in (0, 3, 5):
            one = tiny_model.local_lighting(feats1, xy[i:i + 1]).z_local
            torch.testing.assert_close(all_[:, i:i + 1], one, atol=1e-6, rtol=1e-5)

    def test_batch_independent(self, tiny_model, feats1, feats2):
        xy = _pixels(4)
        torch.testing.assert_close(tiny_model.local_lighting(feats2, xy).z_local[:1],
                                   tiny_model.local_lighting(feats1, xy).z_local, atol=1e-5, rtol=1e-4)

    def test_convention_visibility_rule(self, tiny_model, feats2):
        """sun_on is False exactly for "shadowed" pixels; lit needs a sun; the visibility is scaled by P(sun)."""
        loc = tiny_model.local_lighting(feats2, _pixels(6))
        g = tiny_model.global_lighting(feats2)
        for b in range(2):
            for n, c in enumerate(loc.visibility_class[b]):
                assert bool(loc.sun_on[b, n]) == (c != "shadowed")
                if not bool(g.has_sun[b]):
                    assert c == "shadowed"
            assert (loc.sun_visibility[b] <= 1 - g.no_sun_prob[b] + 1e-6).all()

    def _with_vis(self, tiny_model, feats2, M_vis, no_sun=(0.1, 0.1)):
        """Features with a chosen M_vis and sun verdict (the cached fields the facade reads)."""
        g = dataclasses.replace(tiny_model.global_lighting(feats2), no_sun_prob=torch.tensor(no_sun),
                                has_sun=torch.tensor(no_sun) < 0.5)
        return dataclasses.replace(feats2, M_vis=M_vis, global_=g)

    def test_convention_shadow_rule(self, tiny_model, feats2):
        """A pixel is "shadowed" when its whole 7x7 M_vis patch is <= 0.25, "lit" when all >= 0.75, else uncertain;
        at the borders the patch is shifted inward. sun_visibility = mean of the patch x P(sun)."""
        M = torch.ones(2, 1, 240, 320)
        M[:, :, :, :160] = 0.0  # left half in shadow
        M[1, :, :7, 313:] = 0.1  # top-right 7x7 corner of image 1 shadowed (the inward-shifted corner patch)
        # x = 157 / 162: one lit / one shadowed column in the 7-wide patch -> mean says shadow / lit, the rule says no
        xy = torch.tensor([[10.0, 120.0], [310.0, 120.0], [160.0, 120.0], [319.5, -0.5], [-0.5, 239.5],
                           [157.0, 120.0], [162.0, 120.0], [156.4, 120.0]])
        f = self._with_vis(tiny_model, feats2, M, no_sun=(0.2, 0.4))
        loc = tiny_model.local_lighting(f, xy)
        tail = ["uncertain", "uncertain", "shadowed"]
        assert loc.visibility_class[0] == ["shadowed", "lit", "uncertain", "lit", "shadowed"] + tail
        assert loc.visibility_class[1] == ["shadowed", "lit", "uncertain", "shadowed", "shadowed"] + tail
        assert loc.sun_on.tolist() == [[False, True, True, True, False, True, True, False],
                                       [False, True, True, False, False, True, True, False]]
        torch.testing.assert_close(loc.sun_visibility[:, 1], torch.tensor([0.8, 0.6]))
        torch.testing.assert_close(loc.sun_visibility[:, 0], torch.zeros(2))
        torch.testing.assert_close(loc.sun_visibility[0, 2], torch.tensor(4 / 7 * 0.8))  # columns 157..163: 4 lit

    def test_convention_no_sun_is_shadowed(self, tiny_model, feats2):
        f = self._with_vis(tiny_model, feats2, torch.ones(2, 1, 240, 320), no_sun=(0.9, 0.1))
        loc = tiny_model.local_lighting(f, XY5)
        assert set(loc.visibility_class[0]) == {"shadowed"} and set(loc.visibility_class[1]) == {"lit"}
        assert (loc.sun_visibility[0] <= 0.1 + 1e-6).all()

    @pytest.mark.parametrize("shape", [(5, 3), (5,), (3, 5, 2), (1, 5, 2, 1)])
    def test_exception_shape(self, tiny_model, feats2, shape):
        with pytest.raises(ShapeError, match="xy_net"):
            tiny_model.local_lighting(feats2, torch.zeros(shape))

    @pytest.mark.parametrize("bad", [float("nan"), float("inf")])
    def test_exception_not_finite(self, tiny_model, feats2, bad):
        xy = _pixels(3)
        xy[1, 0] = bad
        with pytest.raises(InputError, match="xy_net"):
            tiny_model.local_lighting(feats2, xy)


class TestDecodeDome:
    @pytest.mark.parametrize("B", [1, 2])
    def test_cardinality(self, tiny_model, B):
        z_sky, z_sun = _codes(B)
        d = tiny_model.decode_dome(z_sky, z_sun, _sun(40.0, 10.0).expand(B, 3))
        for t, C in ((d.P_sky, 3), (d.P_sun, 3), (d.M_sun, 1), (d.P_global, 3)):
            assert t.shape == (B, C, 32, 128)
        assert _finite(d.P_sky, d.P_sun, d.M_sun, d.P_global)
        assert (d.P_sky >= 0).all() and (d.P_sun >= 0).all() and (d.P_global >= 0).all()

    @pytest.mark.parametrize("B", [1, 2])
    def test_convention_no_sun(self, tiny_model, B):
        """Without a sun P_sun and M_sun are 0 and the dome is the sky alone."""
        z_sky, z_sun = _codes(B)
        d = tiny_model.decode_dome(z_sky, z_sun, None)
        assert float(d.P_sun.abs().sum()) == 0 and float(d.M_sun.abs().sum()) == 0
        assert torch.equal(d.P_global, d.P_sky)
        e = tiny_model.decode_dome(z_sky, z_sun, _sun(40.0, 10.0).expand(B, 3), torch.zeros(B, dtype=torch.bool))
        assert float(e.P_sun.abs().sum()) == 0 and float(e.M_sun.abs().sum()) == 0
        torch.testing.assert_close(e.P_sky, d.P_sky)

    def test_convention_sun_patch(self, tiny_model):
        """M_sun is the 8x8 patch of SPEC §2.3 (wrapping at the seam) that D_sun decodes; P_global = P_sky + P_sun,
        P_sun the sun alone: a sub-pixel splat of at most 4 pixels inside the patch (SPEC §2.3, "The sun in a
        panorama"), carrying the decoded patch's excess over the sky."""
        z_sky, z_sun = _codes(2)
        s = torch.stack([_sun(40.0, 10.0), _sun(20.0, 179.5)])
        d = tiny_model.decode_dome(z_sky, z_sun, s)
        assert torch.equal(d.M_sun, sun_mask(s))
        assert d.M_sun[0].sum() == 64 and d.M_sun[1].sum() == 64
        assert d.M_sun[1, 0, :, 0].sum() > 0 and d.M_sun[1, 0, :, 127].sum() > 0  # wraps at +-180 deg
        torch.testing.assert_close(d.P_global, d.P_sky + d.P_sun)
        lit = d.P_sun.amax(1, keepdim=True) > 0
        assert (lit.flatten(1).sum(1) <= 4).all() and (lit.flatten(1).sum(1) >= 1).all()
        assert not (lit & ~d.M_sun.bool()).any()

    def test_mixed_batch(self, tiny_model):
        """has_sun per image: the sunny image is decoded as if alone, the other gets no sun."""
        z_sky, z_sun = _codes(2)
        s = torch.stack([_sun(40.0, 10.0), _sun(60.0, -90.0)])
        d = tiny_model.decode_dome(z_sky, z_sun, s, torch.tensor([False, True]))
        assert float(d.M_sun[0].sum()) == 0 and float(d.P_sun[0].abs().sum()) == 0
        one = tiny_model.decode_dome(z_sky[1:], z_sun[1:], s[1:])
        torch.testing.assert_close(d.P_global[1:], one.P_global, atol=1e-4, rtol=1e-3)  # batch-size conv noise

    def test_sun_below_horizon(self, tiny_model):
        z_sky, z_sun = _codes(1)
        d = tiny_model.decode_dome(z_sky, z_sun, _sun(-10.0, 0.0)[None])
        assert float(d.M_sun.sum()) == 0 and float(d.P_sun.abs().sum()) == 0

    @pytest.mark.parametrize(("zs", "zu"), [((1, 15), (1, 45)), ((1, 16), (1, 44)), ((2, 16), (1, 45)),
                                             ((16,), (45,)), ((1, 16, 1), (1, 45))])
    def test_exception_code_shape(self, tiny_model, zs, zu):
        with pytest.raises(InputError, match="code"):
            tiny_model.decode_dome(torch.zeros(zs), torch.zeros(zu), None)

    @pytest.mark.parametrize("which", ["sky", "sun"])
    @pytest.mark.parametrize("bad", [float("nan"), float("inf")])
    def test_exception_not_finite(self, tiny_model, which, bad):
        z_sky, z_sun = _codes(2)
        (z_sky if which == "sky" else z_sun)[1, 3] = bad
        with pytest.raises(InputError, match=f"{which}_code"):
            tiny_model.decode_dome(z_sky, z_sun, None)

    def test_exception_sun_dir(self, tiny_model):
        z_sky, z_sun = _codes(2)
        with pytest.raises(InputError, match="sun_dir"):
            tiny_model.decode_dome(z_sky, z_sun, torch.zeros(1, 3))
        with pytest.raises(InputError, match="sun_dir"):
            tiny_model.decode_dome(z_sky, z_sun, torch.full((2, 3), float("nan")))


class TestRenderLocal:
    @pytest.mark.parametrize("N", [0, 1, 5])
    def test_cardinality(self, tiny_model, N):
        z_sky, z_sun = _codes(N)
        z_local = torch.randn(N, 64, generator=torch.Generator().manual_seed(1))
        P, M_sil = tiny_model.render_local(z_local, z_sky, z_sun, _sun(35.0, -40.0).expand(N, 3))
        assert P.shape == (N, 3, 64, 128) and M_sil.shape == (N, 1, 64, 128)
        assert _finite(P, M_sil) and (P >= 0).all() and (M_sil >= 0).all() and (M_sil <= 1).all()

    def test_convention_composition(self, tiny_model, render_case):
        """P_local = pad(P_global) (1 - M_sil) + P_app M_sil: the dome shows through where M_sil is ~ 0."""
        c = render_case
        P, M_sil, dome = c["on"], c["M_sil"], c["dome"]
        rest = P[:, :, :32] - dome.P_global * (1 - M_sil[:, :, :32])  # = P_app M_sil >= 0
        assert (rest >= -1e-4 * (1 + P[:, :, :32].abs())).all()
        P2, M2 = tiny_model.render_local(c["z_local"][:1], c["z_sky"][:1], c["z_sun"][:1], c["s"][:1])
        torch.testing.assert_close(P2, P[:1], atol=1e-3, rtol=1e-3)  # decoding the dome itself = passing it
        torch.testing.assert_close(M2, M_sil[:1], atol=1e-5, rtol=1e-4)
        assert torch.equal(c["M_sil_off"], M_sil)  # the silhouette does not depend on the sun

    def test_convention_sun_off_removes_sun(self, render_case):
        """sun_on=False (confidently shadowed) removes exactly the dome's sun, P_sun, whatever M_sil is there (SPEC §2.3:
        the verdict decides); nothing else changes."""
        c = render_case
        N, on, off, M_sil, dome = c["N"], c["on"], c["off"], c["M_sil"], c["dome"]
        diff = on - off
        torch.testing.assert_close(diff[:, :, :32], dome.P_sun, rtol=1e-3, atol=2e-3)
        assert float(diff[:, :, 32:].abs().max()) == 0  # nothing changes below the horizon
        assert float(diff.abs().max()) > 0
        torch.testing.assert_close(c["mixed"][[0, 2]], on[[0, 2]])
        torch.testing.assert_close(c["mixed"][1], off[1])

    def test_convention_sun_weight_scales_the_sun(self, tiny_model, render_case):
        """A float sun_on keeps that fraction of the direct sun: weight w gives off + w (on - off), so 1 and 0 are
        the bool cases; values outside [0, 1] are clamped and a NaN weight is refused."""
        c = render_case
        N, on, off, dome = c["N"], c["on"], c["off"], c["dome"]
        w = torch.tensor([0.0, 0.3, 1.0])[:N]
        P, _ = tiny_model.render_local(c["z_local"], c["z_sky"], c["z_sun"], c["s"], sun_on=w, dome=dome)
        torch.testing.assert_close(P, off + w.view(-1, 1, 1, 1) * (on - off), rtol=1e-3, atol=2e-3)
        P2, _ = tiny_model.render_local(c["z_local"], c["z_sky"], c["z_sun"], c["s"], sun_on=w * 4 - 1.5, dome=dome)
        torch.testing.assert_close(P2[[0, N - 1]], torch.stack([off[0], on[N - 1]]), rtol=1e-3, atol=2e-3)
        with pytest.raises(InputError, match="sun_on"):
            tiny_model.render_local(c["z_local"], c["z_sky"], c["z_sun"], c["s"], sun_on=torch.full((N,), float("nan")),
                                    dome=dome)

    def test_sun_off_keeps_sky(self, render_case):
        """A shadowed point still sees the sky around the sun: in the sun patch, P_local >= P_sky (1 - M_sil)."""
        c = render_case
        off, M_sil, dome, N = c["off"], c["M_sil"], c["dome"], c["N"]
        patch = dome.M_sun.bool().expand(N, 3, 32, 128)
        lower_bound = (dome.P_sky * (1 - M_sil[:, :, :32]))[patch]
        assert (off[:, :, :32][patch] >= lower_bound - 1e-4 * (1 + lower_bound)).all()

    def test_no_sun(self, tiny_model, render_case):
        """sun_dir None: no P_sun and M_cos = 0, the same as a sun flagged absent."""
        c = render_case
        args = (c["z_local"][:2], c["z_sky"][:2], c["z_sun"][:2])
        a, _ = tiny_model.render_local(*args, None)
        b, _ = tiny_model.render_local(*args, c["s"][:2], has_sun=torch.zeros(2, dtype=torch.bool))
        torch.testing.assert_close(a, b)
        assert not torch.allclose(a[:, :, :32], c["on"][:2, :, :32])

    @pytest.mark.parametrize(("zl", "zs", "zu"), [((2, 63), (2, 16), (2, 45)), ((2, 64), (3, 16), (3, 45)),
                                                   ((2, 64), (2, 15), (2, 45)), ((2, 64), (2, 16), (2, 46)),
                                                   ((64,), (1, 16), (1, 45))])
    def test_exception_code_shape(self, tiny_model, zl, zs, zu):
        with pytest.raises(InputError, match="code"):
            tiny_model.render_local(torch.zeros(zl), torch.zeros(zs), torch.zeros(zu), None)

    def test_exception_not_finite(self, tiny_model):
        z_sky, z_sun = _codes(2)
        z_local = torch.zeros(2, 64)
        z_local[0, 0] = float("nan")
        with pytest.raises(InputError, match="local_code"):
            tiny_model.render_local(z_local, z_sky, z_sun, None)


class TestSunLight:
    def test_cardinality(self, tiny_model):
        z_sky, z_sun = _codes(2)
        s = _sun(40.0, 10.0).expand(2, 3)
        dome = tiny_model.decode_dome(z_sky, z_sun, s)
        E = tiny_model.sun_light(dome)
        assert E.shape == (2, 3) and _finite(E) and (E >= 0).all()

    def test_convention_matches_integral(self, tiny_model):
        z_sky, z_sun = _codes(1)
        s = _sun(40.0, 10.0)[None]
        dome = tiny_model.decode_dome(z_sky, z_sun, s)
        want = ((dome.P_global - dome.P_sky).clamp_min(0) * solid_angle(32)).sum(dim=(-2, -1))
        torch.testing.assert_close(tiny_model.sun_light(dome), want)
        torch.testing.assert_close(want, (dome.P_sun * solid_angle(32)).sum(dim=(-2, -1)), rtol=1e-4, atol=1e-6)

    def test_zero_without_sun(self, tiny_model):
        z_sky, z_sun = _codes(2)
        s = _sun(40.0, 10.0).expand(2, 3)
        dome = tiny_model.decode_dome(z_sky, z_sun, None)
        assert float(tiny_model.sun_light(dome).abs().sum()) == 0
        dome = tiny_model.decode_dome(z_sky, z_sun, s)
        E = tiny_model.sun_light(dome, torch.tensor([True, False]))
        assert float(E[1].abs().sum()) == 0

    def test_exception(self, tiny_model):
        z_sky, z_sun = _codes(1)
        with pytest.raises(InputError, match="dome"):
            tiny_model.sun_light(z_sun)


class TestEstimate:
    @pytest.mark.parametrize(("B", "N"), [(1, 0), (1, 1), (1, 5), (2, 0), (2, 5)])
    def test_cardinality(self, tiny_model, tiny_image, est2, B, N):
        out = est2 if (B, N) == (2, 5) else tiny_model.estimate(tiny_image[:B], XY5[:N])
        assert out["P_local"].shape == (B, N, 3, 64, 128) and out["M_sil"].shape == (B, N, 1, 64, 128)
        assert out["local"].z_local.shape == (B, N, 64)
        assert out["dome"].P_global.shape == (B, 3, 32, 128)
        assert _finite(out["P_local"], out["M_sil"], out["dome"].P_global, out["global"].sun_dir)
        assert (out["P_local"] >= 0).all()

    def test_global_only(self, tiny_model, image1):
        """Without pixels the local branch never runs (SPEC §5)."""
        out = tiny_model.estimate(image1)
        assert "P_local" not in out and "local" not in out
        assert out["features"].F_local is None

    def test_corners(self, est2):
        """The four grid corners (XY5[:4]) give finite panoramas, in [0, 1] silhouettes."""
        P, M = est2["P_local"][:, :4], est2["M_sil"][:, :4]
        assert _finite(P, M) and (M >= 0).all() and (M <= 1).all()

    def test_matches_steps(self, tiny_model, feats2, est2):
        """estimate() = encode -> global_lighting -> decode_dome -> local_lighting -> render_local."""
        g = tiny_model.global_lighting(feats2)
        loc = tiny_model.local_lighting(feats2, XY5)
        torch.testing.assert_close(loc.z_local, est2["local"].z_local)
        b, n = 1, 4
        P, M = tiny_model.render_local(loc.z_local[b, n:n + 1], g.z_sky[b:b + 1], g.z_sun[b:b + 1],
                                       g.sun_dir[b:b + 1], g.has_sun[b:b + 1], loc.sun_weight[b, n:n + 1])
        torch.testing.assert_close(est2["P_local"][b, n], P[0], atol=1e-3, rtol=1e-3)  # batch-size conv noise
        torch.testing.assert_close(est2["M_sil"][b, n], M[0], atol=1e-5, rtol=1e-4)

    def test_sun_direction_reported(self, est2):
        g = est2["global"]
        el, az = dir_to_elaz(g.sun_dir)
        torch.testing.assert_close(el, g.sun_el)
        torch.testing.assert_close(az, g.sun_az)

    def test_exception(self, tiny_model, image1):
        with pytest.raises(InputError):
            tiny_model.estimate(image1, torch.tensor([[float("nan"), 0.0]]))
        with pytest.raises(ShapeError):
            tiny_model.estimate(image1[:, :2])


class TestSunVerdict:
    """The no-sun class decides whether an image has a sun (threshold 0.5); overcast skips the sun decoder."""

    @staticmethod
    def _force_no_sun(monkeypatch, model, p_no_sun: float):
        real = model.estimator.global_codes

        def fake(F_global):
            z_sky, z_sun, logits = real(F_global)
            logits = logits.clone()
            rest = torch.logsumexp(torch.cat([logits[:, :NO_SUN], logits[:, NO_SUN + 1:]], 1), dim=1)
            logits[:, NO_SUN] = rest + math.log(p_no_sun / (1 - p_no_sun))
            return z_sky, z_sun, logits

        monkeypatch.setattr(model.estimator, "global_codes", fake)

    @pytest.mark.parametrize(("p", "sunny"), [(0.45, True), (0.55, False)])
    def test_convention_threshold(self, tiny_model, feats1, monkeypatch, p, sunny):
        self._force_no_sun(monkeypatch, tiny_model, p)
        f = dataclasses.replace(feats1, global_=None, M_vis=None, F_local=None)
        g = tiny_model.global_lighting(f)
        torch.testing.assert_close(g.no_sun_prob, torch.tensor([p]))
        assert g.has_sun.tolist() == [sunny]

    def test_convention_overcast(self, tiny_model, image1, monkeypatch):
        """Overcast: the sun decoder never runs, no sun anywhere, every pixel "shadowed" with no sun in its panorama."""
        self._force_no_sun(monkeypatch, tiny_model, 0.999)

        def boom(*args, **kwargs):
            raise AssertionError("the sun decoder ran for an overcast image")

        monkeypatch.setattr(tiny_model.sun_decoder, "forward", boom)
        out = tiny_model.estimate(image1, XY5[:2])
        g, dome, loc = out["global"], out["dome"], out["local"]
        assert g.has_sun.tolist() == [False]
        assert float(dome.P_sun.abs().sum()) == 0 and float(dome.M_sun.abs().sum()) == 0
        assert torch.equal(dome.P_global, dome.P_sky)
        assert loc.visibility_class == [["shadowed", "shadowed"]] and not loc.sun_on.any()
        assert (loc.sun_visibility <= 1e-3 + 1e-6).all()
        assert _finite(out["P_local"]) and out["P_local"].shape == (1, 2, 3, 64, 128)


def test_solid_angle_normalised_sun_decoding_and_checkpoint(tmp_path):
    """With GlobalAEConfig.sun_solid_angle_norm the decoded sun patch is scaled by sun_patch_scale (same weights), so
    the sun's irradiance is that patch's excess over the sky; the sky is unchanged, and the setting survives a
    save/load."""
    from model.lighting.sun import sun_energy_of, sun_patch_scale, sun_rgb_irradiance

    m = LightingModel.build("tiny", seed=0)
    d = elaz_to_dir(torch.tensor([0.2, 1.3]), torch.tensor([0.5, -2.0])).float()
    z_sky, z_sun = torch.randn(2, 16), torch.randn(2, 45)
    raw = m.decode_dome(z_sky, z_sun, d)
    m.cfg = dataclasses.replace(m.cfg, global_ae=dataclasses.replace(m.cfg.global_ae, sun_solid_angle_norm=True))
    norm = m.decode_dome(z_sky, z_sun, d)
    with torch.no_grad():
        patch = inverse_tonemap(m.sun_decoder(z_sun, norm.M_sun).float()) * sun_patch_scale(d).view(2, 1, 1, 1)
    want = sun_rgb_irradiance(patch, norm.P_sky, norm.M_sun)
    torch.testing.assert_close(sun_energy_of(norm.P_sun), want, rtol=1e-4, atol=1e-6)
    assert torch.equal(norm.P_sky, raw.P_sky) and not torch.allclose(norm.P_sun, raw.P_sun)
    m.save(tmp_path / "n.pt")
    m2 = LightingModel.load(tmp_path / "n.pt")
    assert m2.cfg.global_ae.sun_solid_angle_norm
    assert torch.equal(m2.decode_dome(z_sky, z_sun, d).P_global, norm.P_global)
