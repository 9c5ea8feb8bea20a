"""The "sphere" decoders of the ``small-v2`` preset: codes that survive normalisation, padding as the sphere continues.

The paper's decoders are run through the same property tests as strict xfails: they document what the sphere
decoders fix (a zero-padded D_sun is not equivariant to azimuth rolls, and its code leaks everywhere through
the instance-norm statistics instead of drawing the sun's patch).
"""

from __future__ import annotations

import pytest
import torch

from model.config import DOME_H, DOME_W, PANO_H, PANO_W, SPHERE_DECODER_NOTES, Z_LOCAL, Z_SKY, Z_SUN, get_config
from model.lighting.sun import sun_mask
from model.nets.blocks import SphereConv2d, SphereUpConv, sphere_pad
from model.nets.global_ae import SphereSkyDecoder, SphereSunDecoder, SunDecoder
from model.nets.local_ae import SphereLocalRenderer, SphereSilhouetteDecoder

G = get_config("small-v2").global_ae
L = get_config("small-v2").local_ae
PAPER_G = get_config("small").global_ae


def _dirs(el_deg, az_deg):
    el, az = torch.tensor(el_deg).deg2rad(), torch.tensor(az_deg).deg2rad()
    return torch.stack([el.cos() * az.sin(), el.cos() * az.cos(), el.sin()], -1).float()


def _sun_decoder(kind: str):
    torch.manual_seed(0)
    return (SphereSunDecoder(G) if kind == "sphere" else SunDecoder(PAPER_G)).eval()


PAPER_XFAIL = pytest.param("paper", marks=pytest.mark.xfail(strict=True, reason="the paper's zero-padded D_sun"))


class TestSpherePad:
    def test_columns_wrap_and_pole_rows_turn_half_a_revolution(self):
        x = torch.arange(2 * 4 * 8, dtype=torch.float32).view(1, 2, 4, 8)
        y = sphere_pad(x, 1, top="pole", bottom="replicate")
        assert y.shape == (1, 2, 6, 10)
        assert torch.equal(y[..., 1:-1, 0], x[..., :, -1]) and torch.equal(y[..., 1:-1, -1], x[..., :, 0])
        assert torch.equal(y[..., 0, 1:-1], x[..., 0, :].roll(4, dims=-1))  # past the zenith: az + 180°
        assert torch.equal(y[..., -1, 1:-1], x[..., -1, :])  # horizon: replicated

    def test_two_poles(self):
        x = torch.randn(1, 1, 6, 8)
        y = sphere_pad(x, 2, top="pole", bottom="pole")
        assert torch.equal(y[..., 0, 2:-2], x[..., 1, :].roll(4, -1))
        assert torch.equal(y[..., -1, 2:-2], x[..., -2, :].roll(4, -1))

    @pytest.mark.parametrize("kw", [{"top": "mirror"}, {"bottom": "wrap"}])
    def test_exception_unknown_edge(self, kw):
        with pytest.raises(ValueError, match="edge padding"):
            sphere_pad(torch.zeros(1, 1, 4, 8), 1, **kw)

    def test_exception_pole_needs_even_width(self):
        with pytest.raises(ValueError, match="even width"):
            sphere_pad(torch.zeros(1, 1, 4, 7), 1)

    @pytest.mark.parametrize("k", [1, 5, 17])
    def test_conv_and_upsampling_commute_with_rolls(self, k):
        torch.manual_seed(1)
        x = torch.randn(2, 3, 8, 32)
        conv, up = SphereConv2d(3, 4), SphereUpConv(3, 4)
        assert torch.allclose(conv(x.roll(k, -1)), conv(x).roll(k, -1), atol=1e-5)
        assert torch.allclose(up(x.roll(k, -1)), up(x).roll(2 * k, -1), atol=1e-5)


class TestSunDecoder:
    @pytest.mark.parametrize("kind", ["sphere", PAPER_XFAIL])
    @pytest.mark.parametrize("k", [1, 7, 64, 100])
    def test_equivariant_to_azimuth_rolls_of_the_mask(self, kind, k):
        dec = _sun_decoder(kind)
        torch.manual_seed(2)
        z = torch.randn(3, Z_SUN)
        M = sun_mask(_dirs([20.0, 55.0, 86.0], [-178.0, 3.0, 90.0]))  # one mask wraps across the seam
        with torch.no_grad():
            a, b = dec(z, M.roll(k, -1)), dec(z, M).roll(k, -1)
        assert torch.allclose(a, b, atol=1e-5), float((a - b).abs().max())

    @pytest.mark.parametrize("kind", ["sphere", PAPER_XFAIL])
    def test_code_changes_the_suns_pixels_and_nothing_else(self, kind):
        dec = _sun_decoder(kind)
        torch.manual_seed(3)
        M = sun_mask(_dirs([45.0] * 4, [10.0] * 4))  # sun in the dome's interior, far from every border
        z1, z2 = torch.randn(4, Z_SUN), torch.randn(4, Z_SUN)
        with torch.no_grad():
            d = (dec(z1, M) - dec(z2, M)).abs()
        inside = (d * M).sum() / (3 * M.sum())
        outside = (d * (1 - M)).amax()
        assert inside > 0.02, float(inside)
        assert outside <= 1e-6, float(outside)  # the paper's decoder: the code leaks to the borders and beyond

    def test_code_changes_the_suns_colour(self):
        dec = _sun_decoder("sphere")
        torch.manual_seed(4)
        M = sun_mask(_dirs([30.0] * 8, [-60.0] * 8))
        with torch.no_grad():
            u = dec(torch.randn(8, Z_SUN), M)
        mean = (u * M).sum((-2, -1)) / M.sum((-2, -1))  # (8, 3)
        assert (mean[:, 0] - mean[:, 2]).std() > 1e-2

    def test_output_zero_without_sun(self):
        dec = _sun_decoder("sphere")
        with torch.no_grad():
            u = dec(torch.randn(2, Z_SUN), torch.zeros(2, 1, DOME_H, DOME_W))
        assert torch.count_nonzero(u) == 0


class TestSkyDecoder:
    def test_output_level_per_channel_follows_the_code(self):
        torch.manual_seed(5)
        dec = SphereSkyDecoder(G).eval()
        with torch.no_grad():
            s = dec(torch.randn(16, Z_SKY))
        mean = s.mean((-2, -1))  # (16, 3) per-channel level of each decoded dome
        assert mean.std(0).min() > 2e-2, mean.std(0)
        assert (mean[:, 0] - mean[:, 2]).std() > 1e-2  # the colour, not only the brightness

    def test_level_head_moves_every_pixel_of_a_channel(self):
        torch.manual_seed(6)
        dec = SphereSkyDecoder(G).eval()
        z = torch.randn(2, Z_SKY)
        with torch.no_grad():
            base = dec(z)
            dec.level.fc.bias[0] += 0.5
            shifted = dec(z)
        assert torch.allclose(shifted[:, 0] - base[:, 0], torch.full_like(base[:, 0], 0.5), atol=1e-5)
        assert torch.equal(shifted[:, 1:], base[:, 1:])

    def test_seam_and_shape(self):
        torch.manual_seed(7)
        dec = SphereSkyDecoder(G).eval()
        with torch.no_grad():
            s = dec(torch.randn(4, Z_SKY))
        assert s.shape == (4, 3, DOME_H, DOME_W) and torch.isfinite(s).all()
        seam = (s[..., 0] - s[..., -1]).abs().mean()
        inner = (s[..., 1:] - s[..., :-1]).abs().mean()
        assert seam < 3 * inner  # columns continue across the seam as much as anywhere else


    def test_sky_is_drawn_around_the_sun(self):
        """The sun's direction is an input: moving the sun changes the sky; without a sun (present False) the
        direction is ignored."""
        torch.manual_seed(8)
        dec = SphereSkyDecoder(G).eval()
        z = torch.randn(1, Z_SKY)
        a, b = _dirs([30.0], [-90.0]), _dirs([30.0], [90.0])
        with torch.no_grad():
            sa, sb = dec(z, a, torch.tensor([True])), dec(z, b, torch.tensor([True]))
            na, nb = dec(z, a, torch.tensor([False])), dec(z, b, torch.tensor([False]))
            none = dec(z)
        assert torch.equal(na, nb) and torch.equal(na, none)
        assert (sa - sb).abs().mean() > 0.05 * sa.std() and (sa - na).abs().mean() > 0.05 * sa.std()

    def test_dome_geometry_is_the_angle_to_the_sun(self):
        from model.lighting.panorama import pano_directions
        from model.nets.global_ae import dome_geometry

        s = _dirs([20.0, 70.0], [40.0, -150.0])
        g = dome_geometry(s, torch.tensor([True, False]), 2, DOME_H, DOME_W)
        d = pano_directions(DOME_H)
        torch.testing.assert_close(g[0, 0], d @ s[0], atol=1e-6, rtol=0)
        assert torch.equal(g[1, :2], torch.zeros(2, DOME_H, DOME_W)) and torch.equal(g[0, 1], torch.ones(DOME_H, DOME_W))
        torch.testing.assert_close(g[0, 2], d[..., 2], atol=1e-6, rtol=0)  # sin(elevation)
        coarse = dome_geometry(s, None, 2, 4, 16)  # pixel centres of a coarser grid over the same dome
        assert coarse.shape == (2, 3, 4, 16) and torch.allclose(coarse[:, 1], torch.ones(2, 4, 16))


class TestLocalDecoders:
    def test_renderer_depends_on_z_sun_in_the_interior(self):
        torch.manual_seed(8)
        r = SphereLocalRenderer(L).eval()
        zl, zs, M = torch.randn(2, Z_LOCAL), torch.randn(2, Z_SKY), torch.rand(2, 1, PANO_H, PANO_W)
        with torch.no_grad():
            d = (r(zl, zs, torch.randn(2, Z_SUN), M) - r(zl, zs, torch.randn(2, Z_SUN), M)).abs()
        interior = d[..., 16:48, :].mean()
        border = torch.cat([d[..., :2, :], d[..., -2:, :]], -2).mean()
        assert interior > 1e-2 and interior > 0.3 * border, (float(interior), float(border))

    def test_silhouette_shape_and_range(self):
        torch.manual_seed(9)
        with torch.no_grad():
            m = SphereSilhouetteDecoder(L).eval()(torch.randn(3, Z_LOCAL))
        assert m.shape == (3, 1, PANO_H, PANO_W) and (m > 0).all() and (m < 1).all()
        assert (m[0] - m[1]).abs().mean() > 1e-3


class TestPreset:
    def test_only_the_decoders_differ_from_the_shipped_architecture(self):
        v2, small = get_config("small-v2"), get_config(
            "small", global_ae={"sun_solid_angle_norm": True},
            estimator={"backbone": "effnet_lite0", "sun_head": "compact", "sun_irradiance_head": True})
        assert v2.estimator == small.estimator
        assert v2.global_ae.width == small.global_ae.width and v2.local_ae.width == small.local_ae.width
        assert (v2.global_ae.decoder, v2.local_ae.decoder, small.global_ae.decoder) == ("sphere", "sphere", "paper")
        assert "FiLM" in SPHERE_DECODER_NOTES and "azimuth" in SPHERE_DECODER_NOTES

    @pytest.mark.parametrize("bad", [{"global_ae": {"decoder": "unet"}}, {"local_ae": {"decoder": ""}}])
    def test_exception_unknown_decoder(self, bad):
        with pytest.raises(ValueError, match="decoder"):
            get_config("small-v2", **bad)


SMALL_V2_FP16 = ("visibility_head", "sky_code_head", "sun_code_head", "sun_irradiance_head", "sun_position_head")
"""Networks stored as float16 in a small-v2 weights file (``python -m model.train export --fp16 ...``)."""


@pytest.mark.slow
def test_small_v2_weights_file_fits_25_mb(tmp_path):
    from model.facade import LightingModel

    m = LightingModel.build("small-v2", seed=0)
    path = tmp_path / "urbanlight-small-v2.pt"
    m.save(path, fp16_parts=SMALL_V2_FP16)
    size = path.stat().st_size
    assert size <= 25_000_000, size
    back = LightingModel.load(path)
    assert back.cfg == m.cfg
    sd = back.sun_decoder.state_dict()
    assert all(torch.equal(v, m.sun_decoder.state_dict()[k]) for k, v in sd.items())  # decoders kept in float32


class TestEncoders:
    def test_code_adds_a_linear_map_of_the_level_statistics(self):
        """An exposure (a uniform offset in log space) or a colour cast moves the sphere encoders' code by the level
        path's linear map of the statistics' change, on top of what the conv path (its zero padding) lets through."""
        from model.facade import LightingModel
        from model.nets.global_ae import level_stats

        torch.manual_seed(9)
        m = LightingModel.build("small-v2", seed=1)
        for enc in (m.sky_encoder.eval(), m.sun_encoder.eval()):
            x = torch.rand(4, 3, DOME_H, DOME_W) * 0.3 + 0.2
            cast = x.clone()
            cast[:, 0] += 0.1
            for y in (x + 0.1, cast):
                with torch.no_grad():
                    dz = enc(y) - enc(x)
                    W = enc.level.weight.clone()
                    enc.level.weight.zero_()
                    dz_conv = enc(y) - enc(x)
                    enc.level.weight.copy_(W)
                    expected = (level_stats(y) - level_stats(x)) @ W.T
                torch.testing.assert_close(dz - dz_conv, expected, atol=1e-5, rtol=1e-4)
                assert expected.norm(dim=1).min() > 1e-3
        assert m.local_encoder.level is not None and LightingModel.build("small", seed=1).sky_encoder.level is None

    def test_level_stats(self):
        from model.nets.global_ae import LEVEL_BANDS, level_stats

        x = torch.zeros(2, 3, DOME_H, DOME_W)
        x[:, 1, : DOME_H // LEVEL_BANDS] = 1.0  # the top band of the green channel
        s = level_stats(x)
        assert s.shape == (2, 3 * (LEVEL_BANDS + 1))
        bands = s[:, : 3 * LEVEL_BANDS].view(2, 3, LEVEL_BANDS)
        assert torch.equal(bands[:, 1, 0], torch.ones(2)) and bands.sum() == 2
        assert s[0, 3 * LEVEL_BANDS + 1] > 0 and s[0, 3 * LEVEL_BANDS] == 0  # std of green only
