"""The sun in the dome and the local panoramas (SPEC §2.3, "The sun in a panorama"), in-process on a random `tiny`
model: the energy is the reference, the centroid the direction, a local panorama carries w x the sun whatever
M_sil says, the same in the SH add-on path, and without a sun there is none anywhere.

The same properties over HTTP on the shipped weights: tests/service/test_sun_in_panoramas.py.
"""

from __future__ import annotations

import math

import pytest
import torch

from model.facade import LocalLighting
from model.lighting.frame import elaz_to_dir
from model.lighting.sun import sun_centroid, sun_energy_of
from model.modes import sh_panoramas


def _angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    a, b = a.double(), b.double()
    return torch.rad2deg(torch.atan2(torch.linalg.cross(a, b).norm(dim=-1), (a * b).sum(-1)))


def _codes(n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(n, k, generator=g) for k in (16, 45, 64))


def _random_dirs(n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    el = torch.asin(torch.rand(n, generator=g) * (1 - math.sin(math.radians(1.5))) + math.sin(math.radians(1.5)))
    az = torch.rand(n, generator=g) * 2 * math.pi - math.pi
    return elaz_to_dir(el, az).float()


def test_dome_sun_is_the_reference_at_random_directions_and_the_zenith(tiny_model):
    """Energy sum (P_global - P_sky) Omega = the given irradiance (1 %), = sun_light's mean; centroid within 1 deg
    (the splat alone at 50 directions: tests/lighting/test_sun_splat.py)."""
    d = torch.cat([_random_dirs(12, seed=7), torch.tensor([[0.0, 0.0, 1.0]])])
    n = d.shape[0]
    z_sky, z_sun, _ = _codes(n)
    E = torch.linspace(0.5, 40.0, n)
    dome = tiny_model.decode_dome(z_sky, z_sun, d, None, E)
    S = dome.P_global - dome.P_sky
    torch.testing.assert_close(sun_energy_of(S).mean(-1), E, rtol=1e-2, atol=0)
    torch.testing.assert_close(tiny_model.sun_light(dome).mean(-1), E, rtol=1e-2, atol=0)
    ang = _angle_deg(sun_centroid(S), d)
    assert float(ang.max()) < 1.0, ang


def test_local_panorama_carries_w_times_the_sun_whatever_the_silhouette(tiny_model):
    """lit (w = 1): 1 +- 0.01 of the reference; shadowed (w = 0): <= 0.001; w = 0.37: 0.37; P0 = sun weight 0."""
    z_sky, z_sun, z_local = _codes(3, seed=1)
    d = torch.tensor([[0.3, 0.6, 0.74]]).expand(3, 3)
    d = d / d.norm(dim=-1, keepdim=True)
    E = torch.full((3,), 6.0)
    dome = tiny_model.decode_dome(z_sky, z_sun, d, None, E)
    w = torch.tensor([1.0, 0.0, 0.37])
    P, M_sil = tiny_model.render_local(z_local, z_sky, z_sun, d, sun_on=w, dome=dome)
    P0, _ = tiny_model.render_local(z_local, z_sky, z_sun, d, sun_on=torch.zeros(3), dome=dome)
    ratio = sun_energy_of(P - P0).mean(-1) / E
    assert float(ratio[0]) == pytest.approx(1.0, abs=0.01)
    assert abs(float(ratio[1])) <= 1e-3
    assert float(ratio[2]) == pytest.approx(0.37, abs=0.01)
    assert float(_angle_deg(sun_centroid((P - P0)[[0, 2]]), d[[0, 2]]).max()) < 1.0
    # the same with a silhouette that covers the whole sphere: the sun is not cut by it
    torch.testing.assert_close((P - P0)[:, :, :32], w.view(3, 1, 1, 1) * dome.P_sun, rtol=1e-3, atol=1e-3)
    assert float(M_sil.min()) >= 0.0


def test_sh_add_on_panoramas_carry_the_same_sun(tiny_model):
    """The SH add-on path (mode fast) composes the sun the same way: w x the dome's sun, M_sil regardless."""
    z_sky, z_sun, z_local = _codes(2, seed=2)
    d = torch.tensor([[0.0, 0.8, 0.6], [0.5, -0.5, 0.7071]])
    dome = tiny_model.decode_dome(z_sky, z_sun, d, None, torch.tensor([3.0, 9.0]))
    sh = torch.randn(2, 36, 3, generator=torch.Generator().manual_seed(3)) * 0.1
    M_sil = torch.ones(2, 1, 64, 128)
    w = torch.tensor([1.0, 0.5])
    P = sh_panoramas(sh, dome, w, M_sil)
    P0 = sh_panoramas(sh, dome, torch.zeros(2), M_sil)
    torch.testing.assert_close(sun_energy_of(P - P0).mean(-1), torch.tensor([3.0, 4.5]), rtol=1e-2, atol=0)


def test_sun_weight_follows_the_verdict():
    """LocalLighting.sun_weight: lit 1, shadowed 0, uncertain its P(lit) = sun_visibility."""
    loc = LocalLighting(xy_net=torch.zeros(1, 3, 2), z_local=torch.zeros(1, 3, 64),
                        sun_visibility=torch.tensor([[0.9, 0.1, 0.42]]),
                        visibility_class=[["lit", "shadowed", "uncertain"]])
    torch.testing.assert_close(loc.sun_weight, torch.tensor([[1.0, 0.0, 0.42]]))
    assert loc.sun_on.tolist() == [[True, False, True]]


def test_estimate_uses_the_verdicts_weights(tiny_model, tiny_image):
    """estimate(): every point's panorama carries sun_weight x the dome's sun."""
    out = tiny_model.estimate(tiny_image[:1], torch.tensor([[40.0, 200.0], [160.0, 120.0], [300.0, 20.0]]))
    g, dome, loc = out["global"], out["dome"], out["local"]
    if not bool(g.has_sun[0]):
        pytest.skip("the random model sees no sun in this photo")
    N = 3
    rep = lambda t: t.expand(N, *t.shape[1:])  # noqa: E731
    P0, _ = tiny_model.render_local(loc.z_local[0], rep(g.z_sky), rep(g.z_sun), rep(g.sun_dir), rep(g.has_sun),
                                    torch.zeros(N), dome=type(dome)(*(rep(t) for t in (dome.P_sky, dome.P_sun,
                                                                                       dome.M_sun, dome.P_global))))
    E = sun_energy_of(dome.P_sun).mean(-1)
    got = sun_energy_of(out["P_local"][0] - P0).mean(-1) / E
    torch.testing.assert_close(got, loc.sun_weight[0], rtol=1e-2, atol=1e-3)


def test_no_sun_anywhere(tiny_model):
    """sun_dir None (or has_sun False): no sun layer, P_global = P_sky, sun_light zero, panoramas = P0."""
    z_sky, z_sun, z_local = _codes(2, seed=4)
    d = torch.tensor([[0.0, 0.8, 0.6], [0.5, -0.5, 0.7071]])
    for dome in (tiny_model.decode_dome(z_sky, z_sun, None, None, torch.tensor([5.0, 5.0])),
                 tiny_model.decode_dome(z_sky, z_sun, d, torch.tensor([False, False]), torch.tensor([5.0, 5.0]))):
        assert float(dome.P_sun.abs().sum()) == 0.0 and torch.equal(dome.P_global, dome.P_sky)
        assert float(tiny_model.sun_light(dome).abs().sum()) == 0.0
    one = type(dome)(*(t[:1] for t in (dome.P_sky, dome.P_sun, dome.M_sun, dome.P_global)))
    P, _ = tiny_model.render_local(z_local[:1], z_sky[:1], z_sun[:1], None, sun_on=torch.ones(1), dome=one)
    P0, _ = tiny_model.render_local(z_local[:1], z_sky[:1], z_sun[:1], None, sun_on=torch.zeros(1), dome=one)
    assert torch.equal(P, P0)
