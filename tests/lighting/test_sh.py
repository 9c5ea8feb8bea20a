"""Tests of model/lighting/sh.py: basis, projection, irradiance, three.js conversion."""

from __future__ import annotations

import math

import pytest
import torch

from model.lighting.frame import elaz_to_dir
from model.lighting.panorama import DOME_H, PANO_H, PANO_W, dir_to_pixel, pano_directions, solid_angle
from model.lighting.sh import (
    SH_N,
    THREEJS_FROM_LIGHTING,
    dir_to_threejs,
    eval_sh,
    project_sh,
    sh_basis,
    sh_irradiance,
    sh_to_threejs,
)

# three.js SphericalHarmonics3.getBasisAt / getIrradianceAt constants (src/math/SphericalHarmonics3.js), written out
# here so the conversion is checked against three.js's own formulas, not against our module.


def threejs_basis(n: torch.Tensor) -> torch.Tensor:
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    return torch.stack([torch.full_like(x, 0.282095), 0.488603 * y, 0.488603 * z, 0.488603 * x,
                        1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3 * z * z - 1), 1.092548 * x * z,
                        0.546274 * (x * x - y * y)], dim=-1)


def threejs_irradiance(coeff: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    x, y, z = n[..., 0], n[..., 1], n[..., 2]
    w = torch.stack([torch.full_like(x, 0.886227), 2 * 0.511664 * y, 2 * 0.511664 * z, 2 * 0.511664 * x,
                     2 * 0.429043 * x * y, 2 * 0.429043 * y * z, 0.743125 * z * z - 0.247708,
                     2 * 0.429043 * x * z, 0.429043 * (x * x - y * y)], dim=-1)
    return torch.einsum("...k,kc->...c", w, coeff)


def random_dirs(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return d / d.norm(dim=-1, keepdim=True)


class TestShBasis:
    def test_smoke(self):
        assert sh_basis(torch.tensor([0.0, 0.0, 1.0])).shape == (SH_N,)

    def test_cardinality(self):
        assert sh_basis(torch.zeros(2, 5, 3)).shape == (2, 5, 9)

    def test_exception(self):
        with pytest.raises(ValueError):
            sh_basis(torch.zeros(4, 2))

    def test_orthonormal_monte_carlo(self):
        d = random_dirs(400_000)
        Y = sh_basis(d)
        G = 4 * math.pi * (Y.T @ Y) / d.shape[0]
        torch.testing.assert_close(G, torch.eye(9, dtype=torch.float64), atol=2e-2, rtol=0)

    def test_orthonormal_quadrature(self):
        d = pano_directions(PANO_H, dtype=torch.float64)
        om = solid_angle(PANO_H, dtype=torch.float64)
        Y = sh_basis(d).reshape(-1, 9)
        G = (Y * om.reshape(-1, 1)).T @ Y
        torch.testing.assert_close(G, torch.eye(9, dtype=torch.float64), atol=2e-3, rtol=0)

    def test_same_form_as_threejs(self):
        d = random_dirs(50)
        torch.testing.assert_close(sh_basis(d), threejs_basis(d), atol=1e-6, rtol=0)


class TestProjectSh:
    def test_constant(self):
        L = project_sh(torch.full((3, PANO_H, PANO_W), 2.0, dtype=torch.float64))
        assert L.shape == (9, 3)
        torch.testing.assert_close(L[0], torch.full((3,), 2.0 * math.sqrt(4 * math.pi), dtype=torch.float64))
        assert L[1:].abs().max() < 2e-3  # midpoint rule in elevation

    def test_cardinality(self):
        assert project_sh(torch.rand(2, 4, 3, PANO_H, PANO_W)).shape == (2, 4, 9, 3)
        assert project_sh(torch.rand(5, 3, DOME_H, PANO_W)).shape == (5, 9, 3)

    def test_exception(self):
        with pytest.raises(ValueError):
            project_sh(torch.rand(3, 40, PANO_W))
        with pytest.raises(ValueError):
            project_sh(torch.rand(4, PANO_H, PANO_W))

    def test_dome_is_upper_hemisphere(self):
        dome = torch.ones(3, DOME_H, PANO_W, dtype=torch.float64)
        full = torch.zeros(3, PANO_H, PANO_W, dtype=torch.float64)
        full[:, :DOME_H] = 1.0
        torch.testing.assert_close(project_sh(dome), project_sh(full))
        # half a uniform sphere: L_0 = 2 pi * Y_0, L_(1,0) = pi * 0.488603 (∫ z over the upper hemisphere = pi)
        L = project_sh(dome)
        assert abs(L[0, 0] - 2 * math.pi * 0.282095) < 1e-3
        assert abs(L[2, 0] - math.pi * 0.488603) < 1e-2

    def test_single_bright_pixel(self):
        r, c = 10, 100
        pano = torch.zeros(3, PANO_H, PANO_W, dtype=torch.float64)
        pano[:, r, c] = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
        L = project_sh(pano)
        d = pano_directions(PANO_H, dtype=torch.float64)[r, c]
        om = solid_angle(PANO_H, dtype=torch.float64)[r, c]
        expected = om * sh_basis(d)[:, None] * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
        torch.testing.assert_close(L, expected)
        # the reconstruction peaks toward the light
        dirs = pano_directions(PANO_H, dtype=torch.float64).reshape(-1, 3)
        best = eval_sh(L, dirs)[:, 0].argmax()
        assert torch.dot(dirs[best], d) > 0.99

    def test_reconstruction_of_band_limited_light(self):
        coeff = torch.randn(9, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
        d = pano_directions(PANO_H, dtype=torch.float64)
        pano = eval_sh(coeff, d).permute(2, 0, 1)  # (3, H, W)
        torch.testing.assert_close(project_sh(pano), coeff, atol=5e-3, rtol=0)


class TestShIrradiance:
    def test_uniform_sky(self):
        L = project_sh(torch.ones(3, PANO_H, PANO_W, dtype=torch.float64))
        E = sh_irradiance(L, random_dirs(10))
        torch.testing.assert_close(E, torch.full((10, 3), math.pi, dtype=torch.float64), atol=1e-3, rtol=0)

    def test_against_direct_integration(self):
        # a smooth, non-negative light: irradiance from SH is within ~10% of the exact cosine integral
        d = pano_directions(PANO_H, dtype=torch.float64)
        om = solid_angle(PANO_H, dtype=torch.float64)
        s = torch.tensor([0.3, 0.4, 0.866], dtype=torch.float64)
        s = s / s.norm()
        pano = (1.0 + (d @ s).clamp_min(0) ** 2)[None].expand(3, -1, -1)
        n = random_dirs(20, seed=3)
        exact = ((n @ d.reshape(-1, 3).T).clamp_min(0) * (pano[0].reshape(-1) * om.reshape(-1))).sum(-1)
        approx = sh_irradiance(project_sh(pano), n)[:, 0]
        assert ((approx - exact).abs() / exact).max() < 0.1

    def test_matches_threejs_get_irradiance_at(self):
        coeff = torch.randn(9, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
        n = random_dirs(30, seed=4)
        torch.testing.assert_close(sh_irradiance(coeff, n), threejs_irradiance(coeff, n), atol=1e-4, rtol=1e-4)


class TestShToThreejs:
    def test_rotation_is_proper(self):
        R = THREEJS_FROM_LIGHTING
        torch.testing.assert_close(R @ R.T, torch.eye(3, dtype=torch.float64))
        assert abs(torch.linalg.det(R) - 1) < 1e-12
        d = random_dirs(5)
        torch.testing.assert_close(dir_to_threejs(d), d @ R.T)

    def test_convention_light_to_the_right(self):
        # a light at az = +90 deg (camera right) is at three.js +X: right of a camera looking down -Z
        d = elaz_to_dir(torch.tensor(0.0, dtype=torch.float64), torch.tensor(math.pi / 2, dtype=torch.float64))
        torch.testing.assert_close(dir_to_threejs(d), torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
        # the zenith is three.js +Y, camera-forward is three.js -Z
        torch.testing.assert_close(dir_to_threejs(torch.tensor([0.0, 0.0, 1.0])), torch.tensor([0.0, 1.0, 0.0]))
        torch.testing.assert_close(dir_to_threejs(torch.tensor([0.0, 1.0, 0.0])), torch.tensor([0.0, 0.0, -1.0]))

    def test_convention_sh_light_to_the_right(self):
        # one bright pixel at az = +90 deg, el = 0; in three.js the irradiance is largest on the +X normal
        pano = torch.zeros(3, PANO_H, PANO_W, dtype=torch.float64)
        r, c = dir_to_pixel(torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
        pano[:, r, c] = 100.0
        three = sh_to_threejs(project_sh(pano))
        normals = torch.tensor([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                               dtype=torch.float64)
        E = threejs_irradiance(three, normals)[:, 0]
        assert E.argmax() == 0

    def test_same_light_in_both_frames(self):
        coeff = torch.randn(9, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
        d = random_dirs(100, seed=6)
        three = sh_to_threejs(coeff)
        torch.testing.assert_close(eval_sh(coeff, d), torch.einsum("nk,kc->nc", threejs_basis(dir_to_threejs(d)), three),
                                   atol=1e-5, rtol=1e-5)

    def test_equals_projection_in_threejs_frame(self):
        pano = torch.rand(3, PANO_H, PANO_W, dtype=torch.float64, generator=torch.Generator().manual_seed(7))
        d3 = dir_to_threejs(pano_directions(PANO_H, dtype=torch.float64))
        w = threejs_basis(d3) * solid_angle(PANO_H, dtype=torch.float64)[..., None]
        direct = torch.einsum("chw,hwk->kc", pano, w)
        torch.testing.assert_close(sh_to_threejs(project_sh(pano)), direct, atol=1e-4, rtol=1e-4)

    def test_cardinality_and_exception(self):
        assert sh_to_threejs(torch.zeros(4, 9, 3)).shape == (4, 9, 3)
        with pytest.raises(ValueError):
            sh_to_threejs(torch.zeros(8, 3))
