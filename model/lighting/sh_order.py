"""Real spherical harmonics of any order (the SH head's order 5), same convention as :mod:`model.lighting.sh`.

Basis: orthonormal real SH without the Condon–Shortley phase, index ``k = l(l+1) + m``, polar axis z (up),
azimuth ``phi = atan2(y, x)`` in the lighting frame of SPEC §2.1::

    Y_l^0  = K_l^0 P_l^0(z)
    Y_l^m  = sqrt(2) K_l^m P_l^m(z) cos(m phi)      (m > 0)
    Y_l^-m = sqrt(2) K_l^m P_l^m(z) sin(m phi)      (m > 0),    K_l^m = sqrt((2l+1)/(4 pi) (l-m)!/(l+m)!)

computed as polynomials in (x, y, z) (``sin^m(theta) e^{i m phi} = (x + i y)^m``), so they are exact on the
sphere with no angle. For ``order = 2`` (9 functions) this is :func:`model.lighting.sh.sh_basis` exactly.

Example:
    >>> d = torch.tensor([[0.0, 0.0, 1.0]])
    >>> sh_basis_order(d, 5).shape, sh_count(5)
    (torch.Size([1, 36]), 36)
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from model.lighting.panorama import DOME_H, PANO_H, PANO_W, pano_directions, solid_angle

__all__ = ["sh_count", "sh_basis_order", "project_sh_order", "eval_sh_grid", "truncate_sh"]


def sh_count(order: int) -> int:
    """Number of coefficients of bands 0..order: (order + 1)^2."""
    if order < 0:
        raise ValueError(f"SH order must be >= 0, got {order}")
    return (order + 1) ** 2


def sh_basis_order(d: Tensor, order: int) -> Tensor:
    """The (order + 1)^2 real SH basis functions at unit directions d.

    Args:
        d: unit directions (*, 3) in the frame the coefficients live in.
        order: highest band l.

    Returns:
        (*, (order + 1)^2), same dtype as d.
    """
    if d.shape[-1] != 3:
        raise ValueError(f"expected directions of shape (*, 3), got {tuple(d.shape)}")
    n = sh_count(order)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    out: list[Tensor | None] = [None] * n
    # (x + i y)^m as (re, im)
    re, im = [torch.ones_like(x)], [torch.zeros_like(x)]
    for _ in range(order):
        re.append(re[-1] * x - im[-1] * y)
        im.append(re[-2] * y + im[-1] * x)
    for m in range(order + 1):
        # Q_l^m(z): the polynomial factor of P_l^m without sin^m(theta) and without the CS phase
        q_prev = None
        q = torch.full_like(z, float(math.prod(range(2 * m - 1, 0, -2))))  # (2m - 1)!!
        for l in range(m, order + 1):
            if l == m + 1:
                q_prev, q = q, z * (2 * m + 1) * q
            elif l > m + 1:
                q_prev, q = q, ((2 * l - 1) * z * q - (l + m - 1) * q_prev) / (l - m)
            K = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - m) / math.factorial(l + m))
            if m == 0:
                out[l * (l + 1)] = K * q
            else:
                out[l * (l + 1) + m] = math.sqrt(2) * K * q * re[m]
                out[l * (l + 1) - m] = math.sqrt(2) * K * q * im[m]
    return torch.stack(out, dim=-1)  # type: ignore[arg-type]


def _grid_weights(H: int, order: int, device, dtype) -> Tensor:
    d = pano_directions(H, device=device, dtype=dtype)  # (H, W, 3)
    return sh_basis_order(d, order)  # (H, W, K)


def project_sh_order(pano: Tensor, order: int) -> Tensor:
    """Coefficients ``L_k = sum_pixels f(d) Y_k(d) Omega(r)`` of equirectangular panoramas (SPEC §2.2).

    Args:
        pano: (*, 3, H, 128), H = 64 (full sphere) or 32 (dome, lower hemisphere black); any value space
            (linear HDR, or the log space T of SPEC §2.5 as the SH head uses).
        order: highest band.

    Returns:
        (*, (order + 1)^2, 3), computed in float64, returned in pano's dtype.
    """
    if pano.dim() < 3 or pano.shape[-3] != 3 or pano.shape[-1] != PANO_W or pano.shape[-2] not in (PANO_H, DOME_H):
        raise ValueError(f"expected panoramas of shape (*, 3, 64|32, {PANO_W}), got {tuple(pano.shape)}")
    H = pano.shape[-2]
    w = _grid_weights(H, order, pano.device, torch.float64)
    w = w * solid_angle(H, device=pano.device, dtype=torch.float64)[..., None]
    L = torch.einsum("...chw,hwk->...kc", pano.to(torch.float64), w)
    return L.to(pano.dtype if pano.is_floating_point() else torch.float32)


def eval_sh_grid(coeffs: Tensor, H: int = PANO_H) -> Tensor:
    """Band-limited function ``sum_k c_k Y_k`` on the panorama grid's pixel centres.

    Args:
        coeffs: (*, K, 3) with K = (order + 1)^2.  H: 64 (full sphere) or 32 (dome).

    Returns:
        (*, 3, H, 128) in coeffs' dtype.
    """
    K = coeffs.shape[-2]
    order = int(round(math.sqrt(K))) - 1
    if sh_count(order) != K or coeffs.shape[-1] != 3:
        raise ValueError(f"expected coefficients of shape (*, (order+1)^2, 3), got {tuple(coeffs.shape)}")
    w = _grid_weights(H, order, coeffs.device, coeffs.dtype)
    return torch.einsum("...kc,hwk->...chw", coeffs, w)


def truncate_sh(coeffs: Tensor, order: int) -> Tensor:
    """The first (order + 1)^2 coefficients (bands 0..order) of (*, K, 3) coefficients."""
    n = sh_count(order)
    if coeffs.shape[-2] < n:
        raise ValueError(f"cannot truncate {coeffs.shape[-2]} coefficients to order {order} ({n})")
    return coeffs[..., :n, :]
