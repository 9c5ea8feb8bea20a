"""Tests of model/lighting/sh_order.py: any-order real SH, consistent with the order-2 module."""

from __future__ import annotations

import math

import pytest
import torch

from model.lighting.panorama import pano_directions, solid_angle
from model.lighting.sh import project_sh, sh_basis
from model.lighting.sh_order import eval_sh_grid, project_sh_order, sh_basis_order, sh_count, truncate_sh


def _dirs(n: int = 500, seed: int = 0) -> torch.Tensor:
    d = torch.randn(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return d / d.norm(dim=-1, keepdim=True)


class TestBasis:
    def test_order2_equals_sh_module(self):
        d = _dirs()
        torch.testing.assert_close(sh_basis_order(d, 2), sh_basis(d), rtol=0, atol=1e-12)

    def test_orthonormal_order5(self):
        B = sh_basis_order(pano_directions(64, dtype=torch.float64), 5)
        G = torch.einsum("hwk,hwj->kj", B * solid_angle(64, dtype=torch.float64)[..., None], B)
        assert (G - torch.eye(36, dtype=torch.float64)).abs().max() < 2e-3  # midpoint rule in elevation

    def test_convention_addition_theorem(self):
        # sum_m Y_lm(d)^2 = (2l+1)/(4 pi) for every l: pins the normalisation of every band
        B = sh_basis_order(_dirs(), 5)
        for l in range(6):
            s = (B[:, l * l:(l + 1) ** 2] ** 2).sum(-1)
            torch.testing.assert_close(s, torch.full_like(s, (2 * l + 1) / (4 * math.pi)))

    def test_convention_m_sign(self):
        # m > 0 ~ cos(m phi) (x for l=1), m < 0 ~ sin (y), phi measured from +x toward +y
        d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
        B = sh_basis_order(d, 3)
        assert B[0, 3] > 0 and abs(B[0, 1]) < 1e-12 and B[1, 1] > 0 and abs(B[1, 3]) < 1e-12
        assert B[0, 15] > 0 and abs(B[0, 9]) < 1e-12  # l=3: m=+3 ~ cos 3phi, m=-3 ~ sin 3phi

    def test_exception(self):
        with pytest.raises(ValueError):
            sh_basis_order(torch.zeros(3, 2), 2)
        with pytest.raises(ValueError):
            sh_count(-1)


class TestProjection:
    def test_order2_equals_project_sh(self):
        P = torch.rand(2, 3, 64, 128, generator=torch.Generator().manual_seed(1))
        torch.testing.assert_close(project_sh_order(P, 2), project_sh(P), rtol=1e-5, atol=1e-5)

    def test_round_trip_band_limited(self):
        c = torch.randn(2, 36, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
        torch.testing.assert_close(project_sh_order(eval_sh_grid(c), 5), c, rtol=0, atol=5e-3)

    def test_cardinality_and_truncate(self):
        P = torch.rand(4, 3, 32, 128)
        c = project_sh_order(P, 5)
        assert c.shape == (4, 36, 3) and eval_sh_grid(c).shape == (4, 3, 64, 128)
        assert eval_sh_grid(c, 32).shape == (4, 3, 32, 128)
        torch.testing.assert_close(truncate_sh(c, 2), project_sh(P), rtol=1e-4, atol=1e-4)
        with pytest.raises(ValueError):
            eval_sh_grid(torch.zeros(2, 35, 3))
