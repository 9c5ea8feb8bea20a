"""The sub-pixel sun splat (SPEC §2.3, "The sun in a panorama"): energy = the irradiance, centroid on the direction."""

from __future__ import annotations

import math

import pytest
import torch

from model.lighting.compose import compose_local_sun
from model.lighting.frame import elaz_to_dir
from model.lighting.panorama import DOME_H, PANO_H, PANO_W, solid_angle
from model.lighting.sun import (SPLAT_ROWS, splat_sun_subpixel, sun_centroid, sun_energy_of, sun_splat,
                                sun_splat_weights)


def _dirs(el_deg, az_deg) -> torch.Tensor:
    el = torch.as_tensor(el_deg, dtype=torch.float64)
    az = torch.as_tensor(az_deg, dtype=torch.float64)
    return elaz_to_dir(torch.deg2rad(el), torch.deg2rad(az))


def _angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    a, b = a.double(), b.double()
    return torch.rad2deg(torch.atan2(torch.linalg.cross(a, b).norm(dim=-1), (a * b).sum(-1)))


def _random_dirs(n: int, seed: int, min_el: float = 1.5) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    z = torch.rand(n, generator=g, dtype=torch.float64) * (1 - math.sin(math.radians(min_el))) + \
        math.sin(math.radians(min_el))  # uniform over the cap above min_el
    el = torch.rad2deg(torch.asin(z))
    az = torch.rand(n, generator=g, dtype=torch.float64) * 360.0 - 180.0
    return _dirs(el, az)


@pytest.mark.parametrize("height", [DOME_H, PANO_H])
def test_centroid_within_1_degree_at_50_random_directions_and_the_zenith(height):
    """Elevation >= 1.5 degrees: the energy-weighted centroid is the direction (within 1 degree; float32)."""
    d = torch.cat([_random_dirs(50, seed=26), _dirs([90.0], [0.0]), _dirs([1.5], [-180.0])])
    E = torch.rand(d.shape[0], 3, generator=torch.Generator().manual_seed(1)) * 10 + 0.01
    S = sun_splat(d, E, height)
    ang = _angle_deg(sun_centroid(S), d)
    assert float(ang.max()) < 1.0, ang
    assert float(ang[-2]) < 1e-3  # the zenith itself
    assert float(_angle_deg(sun_centroid(sun_splat(d, E, height, torch.float64)), d).max()) < 1e-6  # the rule: exact


@pytest.mark.parametrize("height", [DOME_H, PANO_H])
def test_energy_is_the_irradiance_per_channel(height):
    d = torch.cat([_random_dirs(50, seed=3, min_el=0.0), _dirs([90.0, 0.0, 89.0, 88.6], [0.0, 179.99, 45.0, -180.0])])
    E = torch.rand(d.shape[0], 3, generator=torch.Generator().manual_seed(2)) * torch.tensor([1.0, 100.0, 1e4])
    S = sun_splat(d, E, height)
    torch.testing.assert_close(sun_energy_of(S), E, rtol=1e-5, atol=1e-7)
    assert (S >= 0).all() and torch.isfinite(S).all()


def test_at_most_four_pixels_in_two_rows_away_from_the_zenith_and_none_below_the_dome():
    d = _random_dirs(50, seed=5, min_el=0.0)
    d = d[torch.rad2deg(torch.asin(d[:, 2])) < 88.5]
    S = sun_splat(d, torch.ones(d.shape[0], 3), PANO_H)
    lit = S[:, 0] > 0
    assert (lit.flatten(1).sum(1) <= 4).all() and (lit.flatten(1).sum(1) >= 1).all()
    assert not lit[:, SPLAT_ROWS:].any()  # a local panorama's sun is the dome's, rows 0..31
    rows = lit.any(-1).sum(-1)
    assert (rows <= 2).all()


def test_wraps_at_the_seam():
    """Just behind the camera the splat takes the last and the first column, and the centroid stays at +-180."""
    d = _dirs([30.0, 30.0], [179.5, -179.5])
    S = sun_splat(d, torch.ones(2, 3))
    for b in range(2):
        cols = sorted(set(S[b, 0].nonzero()[:, 1].tolist()))
        assert cols == [0, PANO_W - 1]
    assert float(_angle_deg(sun_centroid(S), d).max()) < 1e-3


def test_zenith_is_a_ring_of_row_0():
    S = sun_splat(_dirs([90.0], [37.0]), torch.tensor([[2.0, 2.0, 2.0]]))
    om = solid_angle(DOME_H)[0, 0]
    torch.testing.assert_close(S[0, :, 0], torch.full((3, PANO_W), 2.0 / (PANO_W * float(om))), rtol=1e-5, atol=0)
    assert float(S[0, :, 1:].abs().sum()) == 0.0


def test_near_the_zenith_the_weights_move_continuously():
    """Between row 0's pair centroid and the zenith, the ring's share grows from 0 to 1; the fractions sum to 1."""
    el = torch.linspace(80.0, 90.0, 201, dtype=torch.float64)
    rows, cols, frac, ring = sun_splat_weights(_dirs(el, torch.full_like(el, 12.3)))
    torch.testing.assert_close(frac.sum(1) + ring, torch.ones_like(ring))
    assert (ring[1:] >= ring[:-1] - 1e-12).all() and float(ring[0]) == 0.0 and float(ring[-1]) == 1.0
    assert (frac >= 0).all()


def test_below_the_horizon_no_sun_and_low_sun_in_the_last_dome_row():
    S = sun_splat(_dirs([-5.0, 0.5], [10.0, 10.0]), torch.ones(2, 3), PANO_H)
    assert float(S[0].abs().sum()) == 0.0
    assert set(S[1, 0].nonzero()[:, 0].tolist()) == {SPLAT_ROWS - 1}
    torch.testing.assert_close(sun_energy_of(S[1:]), torch.ones(1, 3))


def test_adding_is_not_in_place_and_zero_irradiance_adds_nothing():
    pano = torch.rand(2, 3, DOME_H, PANO_W)
    before = pano.clone()
    out = splat_sun_subpixel(pano, _dirs([40.0, 10.0], [10.0, -90.0]).float(), torch.zeros(2, 3))
    assert torch.equal(pano, before) and torch.equal(out, pano)
    out = splat_sun_subpixel(pano, _dirs([40.0, 10.0], [10.0, -90.0]).float(), torch.ones(2, 3))
    torch.testing.assert_close(sun_energy_of(out - pano), torch.ones(2, 3), rtol=1e-4, atol=1e-6)


def test_exception_height():
    with pytest.raises(ValueError, match="height"):
        sun_splat(_dirs([40.0], [0.0]), torch.ones(1, 3), 48)


def test_compose_local_sun_carries_w_times_the_sun_whatever_the_silhouette():
    """P - P0 = w P_sun exactly where M_sil = 1 over the sun (the verdict decides, not the silhouette)."""
    g = torch.Generator().manual_seed(0)
    P_sky = torch.rand(3, 3, DOME_H, PANO_W, generator=g)
    P_sun = sun_splat(_dirs([40.0, 20.0, 60.0], [10.0, 100.0, -170.0]).float(), torch.full((3, 3), 5.0))
    P_app = torch.rand(3, 3, PANO_H, PANO_W, generator=g)
    M_sil = torch.ones(3, 1, PANO_H, PANO_W)  # geometry everywhere, over the sun too
    w = torch.tensor([1.0, 0.0, 0.4])
    P = compose_local_sun(P_sky, P_sun, P_app, M_sil, w)
    P0 = compose_local_sun(P_sky, P_sun, P_app, M_sil, torch.zeros(3))
    torch.testing.assert_close(sun_energy_of(P - P0).mean(-1), 5.0 * w, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(P0, P_app)
    torch.testing.assert_close(compose_local_sun(P_sky, P_sun, P_app, M_sil, None), P_app + torch.cat(
        [P_sun, torch.zeros(3, 3, PANO_H - DOME_H, PANO_W)], 2))
