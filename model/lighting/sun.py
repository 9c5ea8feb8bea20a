"""Sun position on the 8x32 grid (+ no-sun class), the fine mask M_sun, M_cos and the sun splat (SPEC §2.3)."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from model.config import N_SUN_CELLS as N_CELLS
from model.config import N_SUN_CLASSES as N_CLASSES
from model.config import NO_SUN, SUN_COLS, SUN_ROWS
from model.lighting.frame import dir_to_elaz, elaz_to_dir
from model.lighting.panorama import DOME_H, PANO_H, PANO_W, dir_to_pixel, pano_directions, solid_angle
from model.lighting.tonemap import inverse_tonemap
from model.runtime import exact

__all__ = ["SUN_ROWS", "SUN_COLS", "N_CELLS", "NO_SUN", "N_CLASSES", "cell_to_elaz", "elaz_to_cell",
           "LOG_IRRADIANCE_RANGE", "patch_irradiance", "scale_sun_irradiance", "cell_directions", "sun_class", "sun_mask", "cos_mask", "refine_sun", "mean_sun_direction",
           "mirror_sun_probs", "top_k_cells", "splat_sun", "SUN_REF_ROW", "sun_patch_scale", "sun_radiance",
           "sun_patch_target", "SPLAT_ROWS", "sun_splat_weights", "sun_splat", "splat_sun_subpixel", "sun_centroid",
           "sun_energy_of", "sun_rgb_irradiance"]

# The coarse grid (model.config, defined once): SUN_ROWS = 8 elevation bands (band 0 at the zenith) and SUN_COLS = 32
# azimuth bands (band 0 starting at az = -180 deg), 11.25 degrees each; N_CELLS = 256 cells, class NO_SUN = 256
# for 'no sun' (overcast, sun hidden or below the horizon), N_CLASSES = 257.
_CELL = math.pi / 16  # 11.25 degrees


def cell_to_elaz(idx: Tensor) -> tuple[Tensor, Tensor]:
    """Centre (el, az) in radians of coarse cells given by class index 32*i + j (0..255).

    Example:
        >>> el, az = cell_to_elaz(torch.tensor([0, 255]))
        >>> [round(math.degrees(v), 3) for v in (*el.tolist(), *az.tolist())]
        [84.375, 5.625, -174.375, 174.375]
    """
    idx = torch.as_tensor(idx)
    i = torch.div(idx, SUN_COLS, rounding_mode="floor")
    j = idx - i * SUN_COLS
    el = math.pi / 2 - (i.to(torch.float64) + 0.5) * _CELL
    az = (j.to(torch.float64) + 0.5) * _CELL - math.pi
    return el.float(), az.float()


def cell_directions(device=None) -> Tensor:
    """Unit directions (256, 3) float32 of the cell centres, in class order."""
    el, az = cell_to_elaz(torch.arange(N_CELLS, device=device))
    return elaz_to_dir(el, az).to(torch.float32)


def elaz_to_cell(el: Tensor, az: Tensor) -> Tensor:
    """Class index 32*i + j of the coarse cell containing (el, az) radians; el < 0 is clipped to band 7.

    Azimuth wraps (any value is accepted).
    """
    el, az = torch.broadcast_tensors(torch.as_tensor(el, dtype=torch.float64), torch.as_tensor(az, dtype=torch.float64))
    i = torch.floor((math.pi / 2 - el) / _CELL).long().clamp(0, SUN_ROWS - 1)
    j = torch.floor((az + math.pi) / _CELL).long().remainder(SUN_COLS)
    return i * SUN_COLS + j


def sun_class(sun_dir: Tensor | None, sunny: Tensor | None = None) -> Tensor:
    """257-way class label: cell of the sun direction, or NO_SUN where not sunny.

    Args:
        sun_dir: (B, 3) directions toward the sun.
        sunny: (B,) bool; None = all sunny. Directions below the horizon count as no sun.
    """
    el, az = dir_to_elaz(sun_dir)
    cls = elaz_to_cell(el, az)
    ok = el > 0
    if sunny is not None:
        ok = ok & sunny.bool()
    return torch.where(ok, cls, torch.full_like(cls, NO_SUN))


def sun_mask(sun_dir: Tensor, present: Tensor | None = None, height: int = DOME_H) -> Tensor:
    """Fine mask M_sun: an 8x8 patch of ones centred on the sun's dome pixel.

    Convention:
        rows [fy-4, fy+4) clipped to the grid, columns [fx-4, fx+4) wrapping in azimuth; all zeros where
        ``present`` is False. ``height`` 32 gives the dome mask, 64 the same patch in a local-grid mask.

    Args:
        sun_dir: (B, 3) directions toward the sun.
        present: (B,) bool, None = all present.

    Returns:
        (B, 1, height, 128) float mask.
    """
    B = sun_dir.shape[0]
    fy, fx = dir_to_pixel(sun_dir, DOME_H)
    rows = torch.arange(height, device=sun_dir.device)
    cols = torch.arange(PANO_W, device=sun_dir.device)
    dr = rows[None, :] - fy[:, None]  # (B, H)
    dc = (cols[None, :] - fx[:, None] + PANO_W // 2).remainder(PANO_W) - PANO_W // 2  # signed, wrapped
    mr = (dr >= -4) & (dr < 4)
    mc = (dc >= -4) & (dc < 4)
    m = (mr[:, :, None] & mc[:, None, :]).to(sun_dir.dtype if sun_dir.is_floating_point() else torch.float32)
    if present is not None:
        m = m * present.to(m.dtype).view(B, 1, 1)
    return m[:, None]


def cos_mask(sun_dir: Tensor, present: Tensor | None = None) -> Tensor:
    """Cosine mask M_cos = clip(-d . s, 0, 1) on the 64x128 grid (zeros where ``present`` is False).

    Returns:
        (B, 1, 64, 128).
    """
    s = sun_dir / torch.linalg.vector_norm(sun_dir, dim=-1, keepdim=True).clamp_min(1e-12)
    d = pano_directions(PANO_H, device=sun_dir.device, dtype=s.dtype)  # (64, 128, 3)
    m = (-(d[None] * s[:, None, None, :]).sum(-1)).clamp(0.0, 1.0)
    if present is not None:
        m = m * present.to(m.dtype).view(-1, 1, 1)
    return m[:, None]


def refine_sun(probs: Tensor) -> tuple[Tensor, Tensor]:
    """Sub-cell sun direction from a 257-way distribution.

    The probability-weighted mean of the cell-centre directions of the argmax cell and its 8 neighbours
    (azimuth wraps; elevation neighbours outside the grid are dropped), normalised. The no-sun class is
    ignored here (the caller decides whether there is a sun).

    Args:
        probs: (B, 257) or (B, 256) probabilities (or non-negative weights).

    Returns:
        (direction (B, 3) unit, argmax cell index (B,)).
    """
    p = probs[:, :N_CELLS].reshape(-1, SUN_ROWS, SUN_COLS).to(torch.float32)
    k = p.flatten(1).argmax(1)
    i0, j0 = torch.div(k, SUN_COLS, rounding_mode="floor"), k % SUN_COLS
    di = torch.tensor([-1, -1, -1, 0, 0, 0, 1, 1, 1], device=p.device)
    dj = torch.tensor([-1, 0, 1, -1, 0, 1, -1, 0, 1], device=p.device)
    ii = i0[:, None] + di[None]
    jj = (j0[:, None] + dj[None]).remainder(SUN_COLS)
    valid = (ii >= 0) & (ii < SUN_ROWS)
    iic = ii.clamp(0, SUN_ROWS - 1)
    w = p[torch.arange(p.shape[0], device=p.device)[:, None], iic, jj] * valid
    w = torch.where(w.sum(1, keepdim=True) > 0, w, (di[None] == 0) & (dj[None] == 0)).to(torch.float32)
    el, az = cell_to_elaz(iic * SUN_COLS + jj)
    d = (elaz_to_dir(el, az) * w[..., None]).sum(1)
    d = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True).clamp_min(1e-12)
    return d, k


@exact  # SPEC §2.3: a unit vector, float32 outside autocast (a bf16 matmul is 1 +- 3e-3 off)
def mean_sun_direction(probs: Tensor) -> Tensor:
    """The sun direction (B, 3) that the model reports: the probability-weighted mean of all 256 cell-centre
    directions, normalised (the no-sun class is ignored; the caller decides whether there is a sun).

    It is the direction the sun-position head is trained for (``expected_direction_loss``), and when the
    distribution is spread (an uncertain azimuth) it hedges between the candidates instead of committing to one
    neighbourhood, which lowers the mean angular error: on a validation split of training scenes (564 photos, one
    compact head) 35.8 degrees mean / 26.2 median against 42.0 / 29.1 for :func:`refine_sun`'s argmax
    neighbourhood. Where the weights are all zero, or cancel to a vector shorter than 1e-6, it falls back to
    :func:`refine_sun`.
    """
    p = probs[:, :N_CELLS].to(torch.float32).clamp_min(0)
    if p.shape[1] != N_CELLS:
        raise ValueError(f"probs: expected (B, {N_CELLS}) or (B, {N_CLASSES}), got {tuple(probs.shape)}")
    d = p @ cell_directions(p.device)
    n = torch.linalg.vector_norm(d, dim=-1, keepdim=True)
    ok = n > 1e-6 * p.sum(1, keepdim=True).clamp_min(1e-30)
    d = d / n.clamp_min(1e-30)
    return d if bool(ok.all()) else torch.where(ok, d, refine_sun(probs)[0])


SUN_REF_ROW = 16
"""Dome row (elevation about 44 degrees) whose pixel solid angle the solid-angle-normalised sun patch refers to."""


def sun_patch_scale(sun_dir: Tensor) -> Tensor:
    """Omega(reference row) / Omega(the sun's dome row), (B,): the factor from a solid-angle-normalised sun patch to
    radiance. A patch of the same values then integrates to the same irradiance at every elevation (the pixels' solid
    angle shrinks as cos(elevation) toward the zenith, so the radiance of a sun of given irradiance grows as 1/cos)."""
    row, _ = dir_to_pixel(sun_dir, DOME_H)
    om = solid_angle(DOME_H, device=sun_dir.device, dtype=torch.float32)[:, 0]
    return om[SUN_REF_ROW] / om[row]


def sun_radiance(u: Tensor, sun_dir: Tensor, normalised: bool) -> Tensor:
    """Linear sun dome (B, 3, H, 128) from D_sun's log-space output ``u``: inverse tonemap, then, for a
    solid-angle-normalised decoder, times :func:`sun_patch_scale`."""
    P = inverse_tonemap(u.float())
    return P * sun_patch_scale(sun_dir).view(-1, 1, 1, 1) if normalised else P


LOG_IRRADIANCE_RANGE = (-7.0, 9.0)
"""ln of the sun irradiance (mean RGB, SPEC §2.5 units x sr) that :func:`scale_sun_irradiance` is given by the
model: the predictions are clamped here (train_s10's 4,263 sunny photos: ln E from -1.0 to 4.2, mean 2.0, sd 0.8)."""


def patch_irradiance(P_sun: Tensor, M_sun: Tensor) -> Tensor:
    """Irradiance (B, 3) of a decoded sun patch: sum over M_sun of P_sun * Omega (P_sun (B, 3, H, 128) linear)."""
    om = solid_angle(P_sun.shape[-2], device=P_sun.device, dtype=torch.float32)
    return (P_sun.float() * M_sun.float() * om).sum(dim=(-2, -1))


def scale_sun_irradiance(P_sun: Tensor, M_sun: Tensor, irradiance: Tensor) -> Tensor:
    """``P_sun`` scaled per item so that its patch's mean-RGB irradiance (:func:`patch_irradiance`) is
    ``irradiance`` (B,), keeping the decoded shape and colour; a patch that decodes to (almost) nothing becomes a
    uniform grey patch of that irradiance. ``irradiance`` must be finite and >= 0 (0 = a sun with no energy)."""
    E = patch_irradiance(P_sun, M_sun).mean(-1)  # (B,)
    target = irradiance.to(P_sun.device, torch.float32)
    ok = E > 1e-8
    scale = torch.where(ok, target / E.clamp_min(1e-8), torch.zeros_like(E))
    out = P_sun * scale.view(-1, 1, 1, 1).to(P_sun.dtype)
    if not bool(ok.all()):
        om = solid_angle(P_sun.shape[-2], device=P_sun.device, dtype=torch.float32)
        area = (M_sun.float() * om).sum(dim=(-2, -1)).clamp_min(1e-12)  # (B, 1)
        flat = (M_sun.float() * (target[:, None] / area)[..., None, None]).expand_as(P_sun).to(P_sun.dtype)
        out = torch.where(ok.view(-1, 1, 1, 1), out, flat)
    return out


def sun_patch_target(H: Tensor, sun_dir: Tensor, normalised: bool) -> Tensor:
    """The linear dome that D_sun's patch reproduces: H itself, or H / :func:`sun_patch_scale` for a
    solid-angle-normalised decoder (tone-map it for a log-space loss)."""
    return H / sun_patch_scale(sun_dir).view(-1, 1, 1, 1) if normalised else H


def mirror_sun_probs(probs: Tensor) -> Tensor:
    """The sun distribution (B, 257) of the left-right mirrored photo: azimuth az -> -az, i.e. cell column
    j -> 31 - j in every elevation band (cell centres sit at (j + 0.5) * 11.25 - 180 degrees); no-sun unchanged.
    An involution."""
    if probs.shape[-1] != N_CLASSES:
        raise ValueError(f"probs: expected (B, {N_CLASSES}), got {tuple(probs.shape)}")
    cells = probs[..., :N_CELLS].reshape(*probs.shape[:-1], SUN_ROWS, SUN_COLS).flip(-1)
    return torch.cat([cells.flatten(-2), probs[..., N_CELLS:]], -1)


def top_k_cells(probs: Tensor, k: int = 3) -> tuple[Tensor, Tensor, Tensor]:
    """The k most probable sun cells: (el (B,k), az (B,k) cell centres in radians, probability (B,k))."""
    p, idx = probs[:, :N_CELLS].topk(k, dim=1)
    el, az = cell_to_elaz(idx)
    return el, az, p


def splat_sun(pano: Tensor, sun_dir: Tensor, irradiance: Tensor) -> Tensor:
    """Add the sun's energy E_sun / Omega_pixel to the pixel containing the sun (SPEC §2.5).

    Args:
        pano: (B, 3, H, 128) linear HDR, H = 64 or 32 (not modified in place).
        sun_dir: (B, 3) directions toward the sun.
        irradiance: (B, 3) sun irradiance (normal incidence) times its visibility; zeros add nothing.

    Returns:
        (B, 3, H, 128).
    """
    H = pano.shape[-2]
    row, col = dir_to_pixel(sun_dir, H)
    el, _ = dir_to_elaz(sun_dir)
    om = solid_angle(H, device=pano.device, dtype=pano.dtype)[row, col]  # (B,)
    add = irradiance.to(pano.dtype) / om[:, None]
    add = torch.where((el[:, None] > -math.pi / 2) & ((H == PANO_H) | (el[:, None] >= 0)), add, torch.zeros_like(add))
    out = pano.clone()
    b = torch.arange(pano.shape[0], device=pano.device)
    out[b, :, row, col] += add
    return out


SPLAT_ROWS = DOME_H
"""The sub-pixel sun splat lives in the dome's rows 0..31 in every panorama (dome and local), so that a local
panorama's sun is the dome's sun pixel for pixel."""


def sun_splat_weights(sun_dir: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Pixels and energy fractions of the sub-pixel sun splat (SPEC §2.3, "The sun in a panorama").

    Rule:
        The sun's energy goes to the 2x2 pixel centres around its direction (two dome rows r0, r0 + 1, two
        columns c0, c0 + 1 wrapping in azimuth), with separable weights ``(1 - a, a)`` over the rows and
        ``(1 - b, b)`` over the columns solved (not interpolated) so that the energy-weighted mean of the pixel-centre
        directions points exactly at the sun: ``b = sin t0 / (sin t0 + sin t1)`` with ``t0, t1`` the azimuth
        distances to the two column centres, then ``a`` from the elevation. Above the top row's centres (within
        1.4 degrees of the zenith) a uniform ring over all 128 pixels of row 0 takes the fraction that lifts the
        centroid to the sun (all of it at the zenith). Below the bottom dome row's centres (elevation < 1.41
        degrees) all of it stays in row 31 (the centroid then sits up to 1.41 degrees above the sun). Directions
        below the horizon (z < -1e-6) get no weight. The fractions sum to 1 (0 below the horizon).

    Args:
        sun_dir: (B, 3) directions toward the sun (any length > 0).

    Returns:
        (rows (B, 4) int64, cols (B, 4) int64, fractions (B, 4) float64, ring (B,) float64): the four pixels with
        their energy fractions, and the fraction spread evenly over row 0's 128 pixels.
    """
    d = sun_dir.to(torch.float64)
    el, az = dir_to_elaz(d)
    up = d[..., 2] / torch.linalg.vector_norm(d, dim=-1).clamp_min(1e-300) > -1e-6
    el = el.clamp(0.0, math.pi / 2)
    step = 2 * math.pi / PANO_W
    u = (az + math.pi) / step - 0.5
    j = torch.floor(u)
    t0 = ((u - j) * step).clamp(0.0, step)  # azimuth past column centre j, in [0, step)
    t1 = step - t0
    b = torch.sin(t0) / (torch.sin(t0) + torch.sin(t1))
    c0 = j.long().remainder(PANO_W)
    c1 = (c0 + 1).remainder(PANO_W)
    m = torch.sqrt(((1 - b) ** 2 + b ** 2 + 2 * b * (1 - b) * math.cos(step)).clamp_min(0.0))  # |mean horizontal|
    r = torch.arange(SPLAT_ROWS, dtype=torch.float64, device=d.device)
    el_r = math.pi / 2 - (r + 0.5) / PANO_H * math.pi  # (32,) row centres
    # elevation of the energy centroid of a column pair in each row: atan(tan el_r / m), decreasing with r
    e_r = torch.atan2(torch.sin(el_r)[None], m[:, None] * torch.cos(el_r)[None])  # (B, 32)
    n_above = (e_r > el[:, None]).sum(1)  # rows whose pair centroid lies above the sun
    B = d.shape[0]
    ring = torch.zeros(B, dtype=torch.float64, device=d.device)
    a = torch.zeros(B, dtype=torch.float64, device=d.device)
    r0 = (n_above - 1).clamp(0, SPLAT_ROWS - 2)
    el0, el1 = el_r[r0], el_r[r0 + 1]
    tan_el = torch.tan(el.clamp_max(math.pi / 2 - 1e-12))
    f0 = torch.sin(el0) - tan_el * m * torch.cos(el0)
    f1 = torch.sin(el1) - tan_el * m * torch.cos(el1)
    mid = (n_above > 0) & (n_above < SPLAT_ROWS)
    a = torch.where(mid, f0 / torch.where(mid, f0 - f1, torch.ones_like(f0)), a).clamp(0.0, 1.0)
    top = n_above == 0  # above row 0's pair centroid: ring + pair in row 0
    low = n_above >= SPLAT_ROWS  # below row 31's pair centroid: the pair in row 31
    ring = torch.where(top, 1.0 - torch.tan(e_r[:, 0]) / torch.tan(el).clamp_min(1e-300), ring).clamp(0.0, 1.0)
    ring = torch.where(el >= math.pi / 2 - 1e-12, torch.ones_like(ring), ring) * top
    r0 = torch.where(top, torch.zeros_like(r0), torch.where(low, torch.full_like(r0, SPLAT_ROWS - 2), r0))
    a = torch.where(top, torch.zeros_like(a), torch.where(low, torch.ones_like(a), a))
    pair = 1.0 - ring
    rows = torch.stack([r0, r0, r0 + 1, r0 + 1], 1)
    cols = torch.stack([c0, c1, c0, c1], 1)
    frac = torch.stack([(1 - a) * (1 - b), (1 - a) * b, a * (1 - b), a * b], 1) * pair[:, None]
    keep = up.to(torch.float64)
    return rows, cols, frac * keep[:, None], ring * keep


def sun_splat(sun_dir: Tensor, irradiance: Tensor, height: int = DOME_H, dtype=torch.float32) -> Tensor:
    """The sun alone as a sub-pixel splat (:func:`sun_splat_weights`): radiance (B, 3, height, 128), zero
    elsewhere, with ``sum(splat * Omega) = irradiance`` per channel and its energy-weighted centroid on ``sun_dir``
    (within 1 degree for elevations >= 1.5 degrees and at the zenith; exactly, up to rounding, above 1.41 degrees).

    Args:
        sun_dir: (B, 3) toward the sun.  irradiance: (B, 3) (or (B,), grey) sun irradiance at normal incidence,
            finite and >= 0.  height: 32 (dome) or 64 (local panorama; the splat stays in rows 0..31).
    """
    if height not in (DOME_H, PANO_H):
        raise ValueError(f"panorama height must be {PANO_H} (local) or {DOME_H} (dome), got {height}")
    B = sun_dir.shape[0]
    E = irradiance.to(sun_dir.device, torch.float64)
    if E.dim() == 1:
        E = E[:, None].expand(B, 3)
    rows, cols, frac, ring = sun_splat_weights(sun_dir)
    om = solid_angle(height, device=sun_dir.device, dtype=torch.float64)[:, 0]  # (height,)
    out = torch.zeros(B, 3, height, PANO_W, dtype=torch.float64, device=sun_dir.device)
    bi = torch.arange(B, device=sun_dir.device)[:, None].expand(B, 4)
    val = frac[..., None] * E[:, None, :] / om[rows][..., None]  # (B, 4, 3) radiance
    out = out.permute(0, 2, 3, 1).index_put((bi, rows, cols), val, accumulate=True).permute(0, 3, 1, 2)
    out[:, :, 0, :] += (ring[:, None] * E / (PANO_W * om[0]))[..., None]
    return out.to(dtype)


def splat_sun_subpixel(pano: Tensor, sun_dir: Tensor, irradiance: Tensor) -> Tensor:
    """``pano`` (B, 3, H, 128) plus the sub-pixel sun splat (:func:`sun_splat`) of ``irradiance`` (B, 3) at
    ``sun_dir`` (not in place); the same contract as :func:`splat_sun` except where the energy lands."""
    return pano + sun_splat(sun_dir, irradiance, pano.shape[-2], pano.dtype)


def sun_centroid(P_sun: Tensor) -> Tensor:
    """Unit energy-weighted mean direction (B, 3) of a sun layer ``P_sun`` (B, 3, H, 128) (e.g. P - P0): the
    normalised sum of the pixel-centre directions times mean-RGB radiance times solid angle."""
    H = P_sun.shape[-2]
    w = P_sun.double().mean(1) * solid_angle(H, device=P_sun.device, dtype=torch.float64)
    v = (w[..., None] * pano_directions(H, device=P_sun.device, dtype=torch.float64)).sum(dim=(1, 2))
    return (v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp_min(1e-300)).to(P_sun.dtype)


def sun_energy_of(P_sun: Tensor) -> Tensor:
    """Irradiance (B, 3) of a sun layer (B, 3, H, 128): ``sum(P_sun * Omega)`` (SPEC §2.2's solid angle)."""
    om = solid_angle(P_sun.shape[-2], device=P_sun.device, dtype=torch.float64)
    return (P_sun.double() * om).sum(dim=(-2, -1)).to(P_sun.dtype)


def sun_rgb_irradiance(P_sun: Tensor, P_sky: Tensor, M_sun: Tensor, irradiance: Tensor | None = None) -> Tensor:
    """The sun's RGB irradiance (B, 3) from a decoded sun patch: its excess over the sky decoder's dome,
    ``sum over M_sun of max(P_sun - P_sky, 0) * Omega`` (the decoded colour), rescaled so that its mean over RGB is
    ``irradiance`` (B,) where that is given (a patch with no excess then gives a grey sun of that irradiance).

    Args:
        P_sun, P_sky: (B, 3, H, 128) linear.  M_sun: (B, 1, H, 128).  irradiance: (B,) finite >= 0, or None.
    """
    om = solid_angle(P_sun.shape[-2], device=P_sun.device, dtype=torch.float64)
    E = ((P_sun.double() - P_sky.double()).clamp_min(0.0) * M_sun.double() * om).sum(dim=(-2, -1))  # (B, 3)
    if irradiance is None:
        return E.float()
    target = irradiance.to(P_sun.device, torch.float64)
    mean = E.mean(-1)
    ok = mean > 1e-12
    scaled = E * (target / mean.clamp_min(1e-12))[:, None]
    return torch.where(ok[:, None], scaled, target[:, None].expand_as(E)).float()
