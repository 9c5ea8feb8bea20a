"""Order-2 real spherical harmonics of panoramas: projection, evaluation, irradiance, three.js export.

Basis (9 functions, index ``k = l(l+1) + m``), orthonormal on the unit sphere (``∫ Y_i Y_j dω = δ_ij``),
**without** the Condon–Shortley phase, written in the lighting frame of SPEC §2.1 (x right, y forward,
z up) for a unit direction ``d = (x, y, z)``::

    k  (l, m)   Y_k(d)
    0  (0,  0)  0.282095                    = 1/2 sqrt(1/pi)
    1  (1, -1)  0.488603 * y                = 1/2 sqrt(3/pi)
    2  (1,  0)  0.488603 * z
    3  (1,  1)  0.488603 * x
    4  (2, -2)  1.092548 * x y              = 1/2 sqrt(15/pi)
    5  (2, -1)  1.092548 * y z
    6  (2,  0)  0.315392 * (3 z^2 - 1)      = 1/4 sqrt(5/pi)
    7  (2,  1)  1.092548 * x z
    8  (2,  2)  0.546274 * (x^2 - y^2)      = 1/4 sqrt(15/pi)

This is the same functional form as three.js's ``SphericalHarmonics3`` (``getBasisAt``), but in our z-up frame;
:func:`sh_to_threejs` re-expresses the same light in three.js's frame.

Coefficients are radiance coefficients ``L_k = ∫ L(d) Y_k(d) dω`` (the projection), shape ``(9, 3)``: row = basis
function, column = R, G, B, in the panorama's linear HDR units (SPEC §2.5). Integrals use the per-row solid angle
of SPEC §2.2 at the pixel centres (midpoint rule: exact in azimuth, ~2e-4 relative error in elevation for
band 2). Irradiance follows Ramamoorthi & Hanrahan (2001):
``E(n) = Σ_k Â_l(k) L_k Y_k(n)`` with ``Â_0 = π``, ``Â_1 = 2π/3``, ``Â_2 = π/4``; a white Lambertian surface
then has outgoing radiance ``E(n)/π``.

three.js (r150+): world frame y up, right-handed; a default camera looks down −z with +x to its right. For the
photo's camera looking along our +y, the mapping is ``(X, Y, Z)_three = (x, z, −y)`` (a proper rotation): a light
at az = +90° (our +x) lies at three's +X, to the right of that camera; the zenith (our +z) is three's +Y.
``SphericalHarmonics3.fromArray(a)`` reads ``a[3k:3k+3]`` as the RGB of coefficient k, and three.js's
``LightProbe`` expects exactly these radiance projections (``getIrradianceAt`` applies the Â_l factors itself:
0.886227 = π·0.282095, 2·0.511664 = (2π/3)·0.488603, 2·0.429043 = (π/4)·1.092548, ...).
So ``sh_to_threejs(L).flatten()`` (27 floats) is what ``new LightProbe(new SphericalHarmonics3().fromArray(a))`` takes as is.

Example:
    >>> import math
    >>> from model.lighting.panorama import PANO_H, PANO_W
    >>> L = project_sh(torch.ones(3, PANO_H, PANO_W))        # constant radiance 1
    >>> round(L[0, 0].item(), 4), L[1:].abs().max().item() < 1e-3  # only Y_0: sqrt(4 pi) = 3.5449
    (3.5449, True)
    >>> E = sh_irradiance(L, torch.tensor([0.0, 0.0, 1.0]))  # irradiance of a uniform sphere: pi
    >>> round(E[0].item(), 3)
    3.142
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from model.lighting.panorama import DOME_H, PANO_H, PANO_W, pano_directions, solid_angle

__all__ = ["SH_N", "SH_BAND", "SH_CONV", "sh_basis", "project_sh", "eval_sh", "sh_irradiance",
           "THREEJS_FROM_LIGHTING", "dir_to_threejs", "SH_TO_THREEJS", "sh_to_threejs"]

SH_N = 9
"""Number of order-2 coefficients."""
SH_BAND = (0, 1, 1, 1, 2, 2, 2, 2, 2)
"""Band l of each coefficient index k."""
SH_CONV = (math.pi, 2 * math.pi / 3, math.pi / 4)
"""Â_l: the clamped-cosine convolution constants of Ramamoorthi & Hanrahan per band l."""

_C0 = 0.5 * math.sqrt(1 / math.pi)
_C1 = 0.5 * math.sqrt(3 / math.pi)
_C2 = 0.5 * math.sqrt(15 / math.pi)
_C20 = 0.25 * math.sqrt(5 / math.pi)
_C22 = 0.25 * math.sqrt(15 / math.pi)

THREEJS_FROM_LIGHTING = torch.tensor([[1.0, 0.0, 0.0],
                                      [0.0, 0.0, 1.0],
                                      [0.0, -1.0, 0.0]], dtype=torch.float64)
"""Rotation R with d_three = R d (ours: x right, y forward, z up; three.js: X right, Y up, Z toward the viewer)."""

_S3 = math.sqrt(3) / 2
SH_TO_THREEJS = torch.tensor([
    # c'_j = sum_i M[j, i] c_i, derived from Y_i(d) = sum_j M[j, i] Y'_j(R d) with (x, y, z) = (X, -Z, Y)
    [1, 0, 0, 0, 0, 0, 0, 0, 0],
    [0, 0, 1, 0, 0, 0, 0, 0, 0],     # Y' (1,-1) ~ Y = z      <- c2
    [0, -1, 0, 0, 0, 0, 0, 0, 0],    # Y' (1, 0) ~ Z = -y     <- -c1
    [0, 0, 0, 1, 0, 0, 0, 0, 0],     # Y' (1, 1) ~ X = x      <- c3
    [0, 0, 0, 0, 0, 0, 0, 1, 0],     # Y' (2,-2) ~ XY = xz    <- c7
    [0, 0, 0, 0, 0, -1, 0, 0, 0],    # Y' (2,-1) ~ YZ = -yz   <- -c5
    [0, 0, 0, 0, 0, 0, -0.5, 0, -_S3],
    [0, 0, 0, 0, -1, 0, 0, 0, 0],    # Y' (2, 1) ~ XZ = -xy   <- -c4
    [0, 0, 0, 0, 0, 0, -_S3, 0, 0.5],
], dtype=torch.float64)
"""9x9 matrix taking our-frame coefficients to three.js-frame coefficients of the same light (exact)."""


def sh_basis(d: Tensor) -> Tensor:
    """The 9 real SH basis functions at unit directions d (see the module docstring for order and constants).

    Args:
        d: unit directions in the frame the coefficients live in, shape (*, 3).

    Returns:
        (*, 9), same dtype as d.
    """
    if d.shape[-1] != 3:
        raise ValueError(f"expected directions of shape (*, 3), got {tuple(d.shape)}")
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    return torch.stack([
        torch.full_like(x, _C0),
        _C1 * y, _C1 * z, _C1 * x,
        _C2 * x * y, _C2 * y * z, _C20 * (3 * z * z - 1), _C2 * x * z, _C22 * (x * x - y * y),
    ], dim=-1)


def project_sh(pano: Tensor) -> Tensor:
    """Radiance SH coefficients L_k = Σ_pixels L(d) Y_k(d) Ω(r) of equirectangular panoramas (SPEC §2.2).

    Convention:
        - a 64-row panorama covers the full sphere; a 32-row sky dome the upper hemisphere, with the lower
          hemisphere taken as black (zero radiance)
        - computed in float64, returned in pano's float dtype; non-finite inputs are not sanitised

    Args:
        pano: linear HDR, shape (*, 3, H, 128) with H = 64 or 32.

    Returns:
        (*, 9, 3): row = basis function k, column = RGB.
    """
    if pano.dim() < 3 or pano.shape[-3] != 3 or pano.shape[-1] != PANO_W or pano.shape[-2] not in (PANO_H, DOME_H):
        raise ValueError(f"expected panoramas of shape (*, 3, 64|32, {PANO_W}), got {tuple(pano.shape)}")
    H = pano.shape[-2]
    d = pano_directions(H, device=pano.device, dtype=torch.float64)  # (H, W, 3)
    w = sh_basis(d) * solid_angle(H, device=pano.device, dtype=torch.float64)[..., None]  # (H, W, 9)
    L = torch.einsum("...chw,hwk->...kc", pano.to(torch.float64), w)
    return L.to(pano.dtype if pano.is_floating_point() else torch.float32)


def eval_sh(sh: Tensor, d: Tensor) -> Tensor:
    """Reconstructed (band-limited) radiance Σ_k L_k Y_k(d).

    Args:
        sh: (*, 9, 3) coefficients.  d: (..., 3) unit directions (broadcast against sh's batch dims).

    Returns:
        (..., 3) RGB.
    """
    return torch.einsum("...k,...kc->...c", sh_basis(d.to(sh.dtype)), sh)


def sh_irradiance(sh: Tensor, n: Tensor) -> Tensor:
    """Irradiance E(n) = Σ_k Â_l(k) L_k Y_k(n) at unit normals n (Ramamoorthi & Hanrahan 2001).

    A white Lambertian surface has outgoing radiance E/π.

    Args:
        sh: (*, 9, 3) radiance coefficients.  n: (..., 3) unit normals, same frame as sh.

    Returns:
        (..., 3) irradiance (same units as the radiance times sr).
    """
    a = torch.tensor([SH_CONV[b] for b in SH_BAND], dtype=sh.dtype, device=sh.device)
    return eval_sh(sh * a[:, None], n)


def dir_to_threejs(d: Tensor) -> Tensor:
    """Directions (*, 3) in our lighting frame -> three.js world frame (X, Y, Z) = (x, z, -y)."""
    return torch.stack([d[..., 0], d[..., 2], -d[..., 1]], dim=-1)


def sh_to_threejs(sh: Tensor) -> Tensor:
    """The same light's coefficients in three.js's frame and ``SphericalHarmonics3`` basis, shape (*, 9, 3).

    ``sh_to_threejs(L).reshape(-1)`` (27 floats, coefficient-major, RGB inner) is the array for
    ``SphericalHarmonics3.fromArray``. Exact: the order-2 bands are closed under rotation.
    """
    if sh.shape[-2:] != (SH_N, 3):
        raise ValueError(f"expected coefficients of shape (*, 9, 3), got {tuple(sh.shape)}")
    M = SH_TO_THREEJS.to(device=sh.device, dtype=sh.dtype)
    return torch.einsum("jk,...kc->...jc", M, sh)
