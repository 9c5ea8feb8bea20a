"""Evaluation metrics of SPEC §4 as pure tensor functions (no files, no model).

Every function works on a batch and returns per-item values; :func:`summarize` turns them into the reported
mean / median. Panoramas are linear HDR in the units of SPEC §2.5, shape (B, 3, H, 128) with H = 64 (local)
or 32 (sky dome); directions are unit vectors toward the sun in the frame of SPEC §2.1.

Definitions (the reported numbers mean exactly this):

- Sun direction: ``E_ang = arccos(clip(u_pred . u_gt, -1, 1))``; ``E_az = wrap(az_pred - az_gt)`` to
  (-180, 180]; ``E_el = el_pred - el_gt``; degrees. Summaries use the absolute values.
- Panorama errors: per panorama, MAE = mean |pred - gt| and RMSE = sqrt(mean (pred - gt)^2) over all 3 x H x 128
  values (or over the values outside an exclusion mask), then averaged over panoramas.
- "Without the sun": the exclusion mask is the 3 x 3 pixels around the true sun and around the predicted sun
  (:func:`sun_window_mask`, radius 1, wrapping in azimuth, clipped at the top and bottom rows).
- Log space: the same errors on ``tonemap(H)`` (paper Eq. 6, both sides clamped to H_MAX as for a loss).
- Sun energy (:func:`sun_energy`): in a 9 x 9 window centred on the sun's pixel (it covers the decoder's whole
  8 x 8 ``M_sun`` patch, and a ground-truth splat that is a pixel off), ``sum max(P - bg, 0) * Omega`` with
  ``bg`` the per-channel median of the ring of pixels just outside the window; the same estimator on the
  predicted and the true panorama. For a splatted sun on a smooth sky this returns the splatted irradiance.
- Sun energy log ratio: ``ln(Ebar_pred / Ebar_gt)`` with ``Ebar`` the mean over R, G, B.
- Probe visibility (:func:`visibility_accuracy`): the predicted class ("lit" 1, "shadowed" 0, "uncertain" -1)
  against the true boolean. ``accuracy`` decides "uncertain" by the soft visibility (lit when >= 0.5: the sun's
  weight in the composed panorama); ``accuracy_strict`` counts it as wrong; ``accuracy_confident`` is over the
  confident verdicts only.
- Relighting (:func:`render_sphere`, i.e. :func:`model.lighting.relight_sphere`): an orthographic S x S view
  along camera-forward (+y) of a unit sphere;
  image right = +x, image up = +z, the viewer at -y. Diffuse: ``rho/pi * sum_w L(w) max(0, n.w) Omega(w)``
  (rho = :data:`DIFFUSE_ALBEDO`). Glossy: a normalised Phong lobe around the mirror direction r of the view
  vector, ``(s+1)/(2 pi) * sum_w L(w) max(0, r.w)^s [n.w > 0] Omega(w)`` (s = :data:`GLOSSY_EXPONENT`, reflectance
  1). A constant environment c renders c * rho (diffuse) and c (glossy, where the lobe is above the surface).
  MAE / RMSE over the sphere's pixels and channels, per sphere.
"""

from __future__ import annotations

import torch
from torch import Tensor

from model.lighting.frame import dir_to_elaz, wrap_azimuth
from model.lighting.panorama import PANO_H, PANO_W, dir_to_pixel, solid_angle
from model.lighting.relight import relight_sphere, sphere_normals
from model.lighting.tonemap import tonemap

__all__ = [
    "DIFFUSE_ALBEDO",
    "ENERGY_RADIUS",
    "EXCLUDE_RADIUS",
    "GLOSSY_EXPONENT",
    "SPHERE_SIZE",
    "log_pano_errors",
    "mask_accuracy",
    "mask_iou",
    "no_sun_accuracy",
    "pano_errors",
    "relight_errors",
    "render_sphere",
    "render_spheres",
    "sphere_normals",
    "summarize",
    "sun_direction_errors",
    "sun_energy",
    "sun_energy_log_ratio",
    "sun_window_mask",
    "visibility_accuracy",
]

DIFFUSE_ALBEDO = 0.8
"""Albedo of the diffuse relighting sphere."""
GLOSSY_EXPONENT = 32.0
"""Phong exponent of the glossy sphere (lobe half-width at half maximum about 12 degrees)."""
SPHERE_SIZE = 64
"""Side in pixels of the rendered sphere image."""
EXCLUDE_RADIUS = 1
"""Half-side of the window around a sun excluded from the 'without sun' errors (1 -> 3 x 3)."""
ENERGY_RADIUS = 4
"""Half-side of the window in which the sun's energy is integrated (4 -> 9 x 9)."""


# ---------------------------------------------------------------------------------------------- sun direction
def sun_direction_errors(d_pred: Tensor, d_gt: Tensor) -> dict[str, Tensor]:
    """Angular, azimuth and elevation errors of sun directions, in degrees.

    Convention:
        ``E_ang`` in [0, 180]; ``E_az`` = az_pred - az_gt wrapped to (-180, 180] (signed); ``E_el`` = el_pred -
        el_gt (signed). Directions need not be unit length.

    Args:
        d_pred: (B, 3).  d_gt: (B, 3).

    Returns:
        {"E_ang", "E_az", "E_el"}, each (B,).
    """
    d_pred, d_gt = d_pred.double(), d_gt.double()
    u = d_pred / torch.linalg.vector_norm(d_pred, dim=-1, keepdim=True).clamp_min(1e-12)
    v = d_gt / torch.linalg.vector_norm(d_gt, dim=-1, keepdim=True).clamp_min(1e-12)
    # atan2(|u x v|, u.v) is accurate near 0 and 180 degrees, where arccos of the clipped dot is not
    ang = torch.atan2(torch.linalg.vector_norm(torch.cross(u, v, dim=-1), dim=-1), (u * v).sum(-1))
    el_p, az_p = dir_to_elaz(u)
    el_g, az_g = dir_to_elaz(v)
    return {"E_ang": torch.rad2deg(ang).float(), "E_az": torch.rad2deg(wrap_azimuth(az_p - az_g)).float(),
            "E_el": torch.rad2deg(el_p - el_g).float()}


def no_sun_accuracy(pred_has_sun: Tensor, gt_has_sun: Tensor) -> dict[str, float]:
    """Sun / no-sun verdicts against the truth.

    Returns:
        ``accuracy`` over all images, ``no_sun_recall`` over the true no-sun images, ``sun_recall`` over the
        true sunny images (NaN where a set is empty), ``n``.
    """
    p, g = pred_has_sun.bool().flatten(), gt_has_sun.bool().flatten()
    ok = (p == g).float()
    nan = float("nan")
    return {"accuracy": ok.mean().item() if ok.numel() else nan,
            "no_sun_recall": ok[~g].mean().item() if (~g).any() else nan,
            "sun_recall": ok[g].mean().item() if g.any() else nan, "n": int(ok.numel())}


# ---------------------------------------------------------------------------------------------- panoramas
def _window_offsets(sun_dir: Tensor, height: int) -> tuple[Tensor, Tensor]:
    """Signed row offset (B, H, 1) and wrapped column offset (B, 1, 128) of every pixel from the sun's pixel."""
    fy, fx = dir_to_pixel(sun_dir, height)
    rows = torch.arange(height, device=sun_dir.device)
    cols = torch.arange(PANO_W, device=sun_dir.device)
    dr = rows[None, :] - fy[:, None]
    dc = (cols[None, :] - fx[:, None] + PANO_W // 2).remainder(PANO_W) - PANO_W // 2
    return dr[:, :, None], dc[:, None, :]


def sun_window_mask(sun_dir: Tensor, present: Tensor | None = None, height: int = PANO_H,
                    radius: int = EXCLUDE_RADIUS) -> Tensor:
    """Pixels within ``radius`` (Chebyshev) of the sun's pixel: a (2r+1)^2 window, wrapping in azimuth.

    Convention:
        the sun's pixel is :func:`~model.lighting.panorama.dir_to_pixel` of the direction (the pixel the splat
        uses); rows are clipped at the top and bottom of the grid, columns wrap; all False where not ``present``.

    Args:
        sun_dir: (B, 3).  present: (B,) bool or None (all present).  height: 64 (local) or 32 (dome).

    Returns:
        (B, 1, height, 128) bool.
    """
    dr, dc = _window_offsets(sun_dir, height)
    m = (dr.abs() <= radius) & (dc.abs() <= radius)
    if present is not None:
        m = m & present.bool().to(m.device).view(-1, 1, 1)
    return m[:, None]


def pano_errors(P_pred: Tensor, P_gt: Tensor, exclude: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Per-panorama MAE and RMSE over all channel values (SPEC §4), optionally outside ``exclude``.

    Args:
        P_pred, P_gt: (B, C, H, W).  exclude: (B, 1, H, W) bool, True = left out (or None).

    Returns:
        (mae (B,), rmse (B,)).
    """
    if P_pred.shape != P_gt.shape:
        raise ValueError(f"prediction {tuple(P_pred.shape)} and ground truth {tuple(P_gt.shape)} differ in shape")
    e = (P_pred.double() - P_gt.double())
    if exclude is None:
        w = torch.ones_like(e)
    else:
        w = (~exclude.bool()).to(e.dtype).expand_as(e)
    n = w.flatten(1).sum(1).clamp_min(1.0)
    mae = (e.abs() * w).flatten(1).sum(1) / n
    rmse = torch.sqrt((e * e * w).flatten(1).sum(1) / n)
    return mae.float(), rmse.float()


def log_pano_errors(P_pred: Tensor, P_gt: Tensor, exclude: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """:func:`pano_errors` in the log-compressed space ``tonemap`` (both sides clamped to H_MAX)."""
    return pano_errors(tonemap(P_pred.float()), tonemap(P_gt.float()), exclude)


def sun_energy(P: Tensor, sun_dir: Tensor, present: Tensor | None = None, radius: int = ENERGY_RADIUS) -> Tensor:
    """Irradiance of the sun in a panorama: ``sum_window max(P - bg, 0) * Omega`` (see the module docstring).

    Convention:
        window = (2r+1)^2 pixels around the sun's pixel (rows clipped, columns wrapping); ``bg`` = per-channel
        median of the pixels at Chebyshev distance r + 1 (the ring just outside). Zeros where not ``present``.

    Args:
        P: (B, 3, H, 128) linear HDR, H = 64 or 32.  sun_dir: (B, 3).  present: (B,) bool or None.

    Returns:
        (B, 3) irradiance (radiance units x sr).
    """
    B, _, H, W = P.shape
    dr, dc = _window_offsets(sun_dir.to(P.device), H)
    cheb = torch.maximum(dr.abs().expand(B, H, W), dc.abs().expand(B, H, W))
    win = (cheb <= radius)[:, None]
    ring = (cheb == radius + 1)[:, None]
    Pd = P.double()
    bg = torch.where(ring, Pd, torch.full_like(Pd, float("nan"))).flatten(2).nanmedian(dim=2).values  # (B, C)
    bg = torch.nan_to_num(bg, nan=0.0)
    om = solid_angle(H, device=P.device, dtype=torch.float64)
    E = ((Pd - bg[:, :, None, None]).clamp_min(0.0) * win * om).sum(dim=(-2, -1))
    if present is not None:
        E = E * present.bool().to(P.device)[:, None]
    return E.float()


def sun_energy_log_ratio(E_pred: Tensor, E_gt: Tensor, eps: float = 1e-6) -> Tensor:
    """``ln((mean_rgb E_pred + eps) / (mean_rgb E_gt + eps))``, (B, 3) -> (B,); 0 when equal."""
    a = E_pred.double().mean(-1).clamp_min(0.0) + eps
    b = E_gt.double().mean(-1).clamp_min(0.0) + eps
    return torch.log(a / b).float()


# ---------------------------------------------------------------------------------------------- visibility
LIT, SHADOWED, UNCERTAIN = 1, 0, -1
"""Codes of the predicted visibility classes."""


def visibility_accuracy(pred_class: Tensor, gt_lit: Tensor, p_vis: Tensor | None = None) -> dict[str, float]:
    """Lit / shadowed accuracy at probe pixels.

    Args:
        pred_class: (N,) int, 1 = "lit", 0 = "shadowed", -1 = "uncertain".
        gt_lit: (N,) bool, the true sun visibility of the surface point.
        p_vis: (N,) the predicted soft visibility in [0, 1] (the weight of the sun in the composed panorama);
            decides "uncertain" pixels in ``accuracy`` (lit when >= 0.5). Without it they count as lit.

    Returns:
        ``accuracy`` (the binary decision: lit / shadowed verdicts as given, uncertain ones by ``p_vis``),
        ``accuracy_uncertain_as_lit``, ``accuracy_strict`` (uncertain counted wrong), ``accuracy_confident``
        (over lit/shadowed verdicts only), ``uncertain_fraction``, ``lit_recall`` and ``shadowed_recall`` (of
        ``accuracy``'s decisions), ``n``. NaN where a set is empty.
    """
    c, g = pred_class.long().flatten(), gt_lit.bool().flatten()
    nan = float("nan")
    if c.numel() == 0:
        return {k: nan for k in ("accuracy", "accuracy_uncertain_as_lit", "accuracy_strict", "accuracy_confident",
                                 "uncertain_fraction", "lit_recall", "shadowed_recall")} | {"n": 0}
    conf = c != UNCERTAIN
    soft_lit = (p_vis.flatten() >= 0.5) if p_vis is not None else torch.ones_like(g)
    decided = torch.where(conf, c == LIT, soft_lit)
    ok = decided == g
    strict = conf & ((c == LIT) == g)
    mean = lambda x: x.float().mean().item() if x.numel() else nan
    return {"accuracy": mean(ok), "accuracy_uncertain_as_lit": mean((c != SHADOWED) == g),
            "accuracy_strict": mean(strict), "accuracy_confident": mean(strict[conf]),
            "uncertain_fraction": mean(~conf), "lit_recall": mean(ok[g]), "shadowed_recall": mean(ok[~g]),
            "n": int(c.numel())}


def mask_accuracy(pred: Tensor, gt: Tensor, threshold: float = 0.5) -> Tensor:
    """Per-item pixel accuracy of a soft mask thresholded at ``threshold`` against a binary one; (B, ...) -> (B,)."""
    p, g = pred.flatten(1) >= threshold, gt.flatten(1) >= 0.5
    return (p == g).float().mean(1)


def mask_iou(pred: Tensor, gt: Tensor, threshold: float = 0.5) -> Tensor:
    """Per-item intersection over union of the positive class (1 when both are empty); (B, ...) -> (B,)."""
    p, g = pred.flatten(1) >= threshold, gt.flatten(1) >= 0.5
    inter, union = (p & g).sum(1).float(), (p | g).sum(1).float()
    return torch.where(union > 0, inter / union.clamp_min(1.0), torch.ones_like(inter))


# ---------------------------------------------------------------------------------------------- relighting
def render_sphere(P: Tensor, kind: str = "diffuse", size: int = SPHERE_SIZE,
                  exponent: float = GLOSSY_EXPONENT) -> tuple[Tensor, Tensor]:
    """Render a diffuse (albedo :data:`DIFFUSE_ALBEDO`) or glossy sphere lit by local panoramas.

    Args:
        P: (B, 3, 64, 128) linear HDR environment (full sphere, SPEC §2.2 grid).

    Returns:
        (values (B, 3, Np) linear HDR of the Np pixels inside the disc, inside (size, size) bool).
    """
    if P.shape[-2:] != (PANO_H, PANO_W):
        raise ValueError(f"expected local panoramas (B, 3, {PANO_H}, {PANO_W}), got {tuple(P.shape)}")
    return relight_sphere(P, kind, size, albedo=DIFFUSE_ALBEDO, exponent=exponent)


def render_spheres(P: Tensor, size: int = SPHERE_SIZE) -> dict[str, Tensor]:
    """``{"diffuse": (B, 3, Np), "glossy": (B, 3, Np)}`` sphere renders (see :func:`render_sphere`)."""
    return {kind: render_sphere(P, kind, size)[0] for kind in ("diffuse", "glossy")}


def relight_errors(P_pred: Tensor, P_gt: Tensor | None = None, size: int = SPHERE_SIZE,
                   R_gt: dict[str, Tensor] | None = None) -> dict[str, tuple[Tensor, Tensor]]:
    """Per-sphere (MAE, RMSE) of diffuse and glossy spheres rendered under predicted vs true local panoramas.

    Args:
        P_pred, P_gt: (B, 3, 64, 128).  R_gt: the true renders from :func:`render_spheres`, instead of P_gt.

    Returns:
        {"diffuse": (mae (B,), rmse (B,)), "glossy": (mae (B,), rmse (B,))}.
    """
    if R_gt is None:
        if P_gt is None:
            raise ValueError("relight_errors needs P_gt or R_gt")
        R_gt = render_spheres(P_gt, size)
    out = {}
    for kind, b in R_gt.items():
        a, _ = render_sphere(P_pred, kind, size)
        e = a.double() - b.double()
        out[kind] = (e.abs().flatten(1).mean(1).float(), torch.sqrt((e * e).flatten(1).mean(1)).float())
    return out


# ---------------------------------------------------------------------------------------------- summaries
def summarize(x: Tensor | list[float], absolute: bool = False) -> dict[str, float | int]:
    """``{"mean", "median", "n"}`` of the finite values of ``x`` (``absolute``: of |x|; NaN when empty)."""
    t = torch.as_tensor(x, dtype=torch.float64).flatten()
    if absolute:
        t = t.abs()
    t = t[torch.isfinite(t)]
    if t.numel() == 0:
        return {"mean": float("nan"), "median": float("nan"), "n": 0}
    # the median of an even count is the mean of the two middle values (torch.median takes the lower one)
    s = t.sort().values
    k = s.numel()
    med = s[k // 2] if k % 2 else 0.5 * (s[k // 2 - 1] + s[k // 2])
    return {"mean": t.mean().item(), "median": med.item(), "n": int(k)}
