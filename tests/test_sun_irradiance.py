"""The explicit sun irradiance: the optional head, the decoded sun scaled to it, and its files.

``EstimatorNetConfig.sun_irradiance_head`` adds a head that regresses ln E of the sun; ``decode_dome`` then draws the
sun as a sub-pixel splat of irradiance E wherever the sun is placed (SPEC §2.3, :func:`model.lighting.sun.sun_splat`);
:func:`model.lighting.sun.scale_sun_irradiance` scales a decoded patch to a given irradiance.
"""

from __future__ import annotations

import math

import pytest
import torch

from model import LightingModel
from model.errors import CheckpointError, InputError
from model.facade import SUN_IRRADIANCE_MAX
from model.lighting.frame import elaz_to_dir
from model.lighting.sun import LOG_IRRADIANCE_RANGE, patch_irradiance, scale_sun_irradiance, sun_energy_of, sun_mask


def _sun(el_deg: float, az_deg: float) -> torch.Tensor:
    return elaz_to_dir(torch.tensor(math.radians(el_deg)), torch.tensor(math.radians(az_deg)))


def _codes(B: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, 16, generator=g), torch.randn(B, 45, generator=g)


@pytest.fixture(scope="module")
def irr_model():
    """A random `tiny` model with the sun-irradiance head."""
    return LightingModel.build("tiny", seed=5, estimator={"sun_irradiance_head": True})


class TestScaleSunIrradiance:
    def test_patch_carries_the_target_and_keeps_shape_and_colour(self):
        g = torch.Generator().manual_seed(0)
        M = sun_mask(torch.stack([_sun(30.0, 0.0), _sun(80.0, 120.0)]))
        P = torch.rand(2, 3, 32, 128, generator=g) * M * torch.tensor([1.0, 2.0, 3.0]).view(1, 3, 1, 1)
        target = torch.tensor([7.5, 0.25])
        out = scale_sun_irradiance(P, M, target)
        torch.testing.assert_close(patch_irradiance(out, M).mean(-1), target)
        ratio = out[P > 0] / P[P > 0]  # one factor per item: the shape and the colour are kept
        for b in range(2):
            r = (out[b] / P[b].clamp_min(1e-12))[P[b] > 0]
            torch.testing.assert_close(r, torch.full_like(r, float(r[0])))
        assert torch.isfinite(ratio).all()

    def test_zero_target_removes_the_sun_and_a_blank_patch_becomes_grey(self):
        M = sun_mask(_sun(45.0, 10.0)[None].expand(2, 3))
        P = torch.stack([torch.rand(3, 32, 128) * M[0], torch.zeros(3, 32, 128)])
        out = scale_sun_irradiance(P, M, torch.tensor([0.0, 4.0]))
        assert float(out[0].abs().sum()) == 0.0
        E = patch_irradiance(out[1:], M[1:])[0]
        torch.testing.assert_close(E, torch.full((3,), 4.0))  # grey: the same in every channel
        assert float(out[1][(M[1].expand(3, -1, -1) == 0)].abs().sum()) == 0.0  # only inside the patch


class TestHead:
    def test_off_by_default_and_on_when_configured(self, tiny_model, irr_model, tiny_image):
        assert not hasattr(tiny_model.estimator, "sun_irradiance_head")
        f = tiny_model.encode(tiny_image)
        assert tiny_model.global_lighting(f).sun_irradiance is None
        g = irr_model.global_lighting(irr_model.encode(tiny_image))
        E = g.sun_irradiance
        assert E.shape == (2,) and torch.isfinite(E).all() and (E > 0).all()
        lo, hi = (math.exp(v) for v in LOG_IRRADIANCE_RANGE)
        assert ((E >= lo * 0.999) & (E <= hi * 1.001)).all()

    def test_extreme_head_output_is_clamped(self, irr_model, tiny_image, monkeypatch):
        est = irr_model.estimator
        for v, want in ((1e30, math.exp(LOG_IRRADIANCE_RANGE[1])), (-1e30, math.exp(LOG_IRRADIANCE_RANGE[0])),
                        (float("nan"), 1.0)):
            monkeypatch.setattr(est, "sun_log_irradiance", lambda F, v=v: torch.full((F.shape[0],), v))
            g = irr_model.global_lighting(irr_model.encode(tiny_image))
            torch.testing.assert_close(g.sun_irradiance, torch.full((2,), want))

    def test_decoded_sun_carries_the_estimate_at_any_position(self, irr_model, tiny_image):
        """The estimate's dome holds the head's irradiance; moved elsewhere the sun keeps it (D_sun alone does not)."""
        out = irr_model.estimate(tiny_image[:1])
        g, dome = out["global"], out["dome"]
        z_sky, z_sun = g.z_sky, g.z_sun
        E = torch.tensor([3.0])
        got, plain = [], []
        for el, az in ((5.0, -60.0), (35.0, 10.0), (85.0, 170.0)):
            s = _sun(el, az)[None]
            d = irr_model.decode_dome(z_sky, z_sun, s, None, E)
            got.append(float(sun_energy_of(d.P_sun).mean()))
            p = irr_model.decode_dome(z_sky, z_sun, s)
            plain.append(float(sun_energy_of(p.P_sun).mean()))
            torch.testing.assert_close(d.P_global, d.P_sky + d.P_sun)  # the sky decoder's dome plus the sun alone
        assert got == pytest.approx([3.0] * 3, rel=1e-4)
        assert max(plain) / min(plain) > 1.01  # without it, the energy moves with the position
        if bool(g.has_sun[0]):
            E_est = float(sun_energy_of(dome.P_sun).mean())
            assert E_est == pytest.approx(float(g.sun_irradiance[0]), rel=1e-4)

    def test_sun_light_reports_the_irradiance(self, irr_model):
        """sun_light (the engine light) integrates P_global - P_sky: the irradiance asked for, bright or dim (its mean
        over RGB within 1 %, SPEC §2.3), with the decoded sun's colour."""
        z_sky, z_sun = _codes(1)
        s = _sun(40.0, 30.0)[None]
        for target in (500.0, 2.0, 0.05):
            dome = irr_model.decode_dome(z_sky, z_sun, s, None, torch.tensor([target]))
            E = irr_model.sun_light(dome)
            assert float(E.mean()) == pytest.approx(target, rel=1e-2)
            plain = irr_model.decode_dome(z_sky, z_sun, s)  # the colour is the decoded sun's
            C = irr_model.sun_light(plain)
            torch.testing.assert_close(E / E.mean(), C / C.mean(), rtol=1e-4, atol=1e-6)

    @pytest.mark.parametrize("bad", [[-1.0], [float("nan")], [float("inf")], [SUN_IRRADIANCE_MAX * 2]])
    def test_exception_bad_value(self, irr_model, bad):
        z_sky, z_sun = _codes(1)
        with pytest.raises(InputError, match="sun_irradiance"):
            irr_model.decode_dome(z_sky, z_sun, _sun(40.0, 0.0)[None], None, torch.tensor(bad))

    def test_exception_shape(self, tiny_model):
        z_sky, z_sun = _codes(2)
        with pytest.raises(InputError, match="sun_irradiance"):
            tiny_model.decode_dome(z_sky, z_sun, _sun(40.0, 0.0)[None].expand(2, 3), None, torch.ones(3))

    def test_without_sun_the_irradiance_changes_nothing(self, tiny_model):
        z_sky, z_sun = _codes(2)
        a = tiny_model.decode_dome(z_sky, z_sun, None, None, torch.tensor([5.0, 0.0]))
        assert float(a.P_sun.abs().sum()) == 0.0 and torch.equal(a.P_global, a.P_sky)


class TestFiles:
    def test_round_trip_keeps_the_head(self, irr_model, tiny_image, tmp_path):
        p = tmp_path / "irr.pt"
        irr_model.save(p)
        back = LightingModel.load(p)
        assert back.cfg.estimator.sun_irradiance_head
        a = irr_model.global_lighting(irr_model.encode(tiny_image)).sun_irradiance
        b = back.global_lighting(back.encode(tiny_image)).sun_irradiance
        torch.testing.assert_close(a, b)

    def test_head_weights_for_a_config_without_it_are_refused(self, tiny_model, irr_model):
        sds = irr_model.state_dicts()
        assert "sun_irradiance_head" in sds and "sun_irradiance_head" not in tiny_model.state_dicts()
        fresh = LightingModel.build("tiny", seed=1)
        with pytest.raises(CheckpointError, match="sun_irradiance_head"):
            fresh.load_state_dicts({"sun_irradiance_head": sds["sun_irradiance_head"]})

    def test_missing_head_weights_are_an_error_when_strict(self, irr_model):
        sds = {k: v for k, v in irr_model.state_dicts().items() if k != "sun_irradiance_head"}
        m = LightingModel.build("tiny", seed=2, estimator={"sun_irradiance_head": True})
        with pytest.raises(CheckpointError, match="sun_irradiance_head"):
            m.load_state_dicts(sds, strict_parts=True)
