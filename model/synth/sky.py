"""Global lighting for the synthetic data: sky parameters and the sky radiance map; pure numpy.

The renderer evaluates the Hosek–Wilkie clear sky (Mitsuba ``sunsky``, sun disk off) on the envmap grid
and the Hosek–Wilkie solar irradiance, and hands both to :func:`compose`, which perturbs the clear sky
(a Preetham/Perez sky mixed in, colour, gradient and horizon-haze jitter), lays a procedural fBm cloud
layer over it (clear, partly cloudy, overcast with a CIE overcast luminance profile) and attenuates the
sun by the cloud along its direction.

Convention:
    - every direction is in the lighting frame of SPEC §2.1 (z up, y = camera forward, x = right),
      which is also the renderer's world frame; azimuth per SPEC: d = (cos el sin az, cos el cos az, sin el).
    - the envmap array (H, W, 3) follows Mitsuba's ``envmap`` emitter with ``to_world = rotate(x, 90°)``:
      row r is at polar angle theta = r * pi / (H - 1) from +z (row 0 the zenith, row H-1 the nadir),
      column c at azimuth az = 2 pi (c + 0.5) / W (az in SPEC's sense), bilinear in between, wrapping in az.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["SkyParams", "sample_sky", "cie_sky", "cie_colour_sky", "SKY_MODELS", "CIE_TYPES", "sun_vector", "envmap_directions", "envmap_lookup", "compose", "dome",
           "preetham", "CONDITIONS", "SUNNY_MIN_TRANSMITTANCE"]

CONDITIONS = ("clear", "partly", "overcast")
CONDITION_P = (0.60, 0.25, 0.15)
SUNNY_MIN_TRANSMITTANCE = 0.35
"""The sun counts as visible (sunny, casts shadows) when the cloud lets through at least this fraction."""
SUN_EL_MIN_DEG, SUN_EL_MAX_DEG = 2.0, 88.0


@dataclass
class SkyParams:
    """All random parameters of one global lighting (plain types, JSON-able)."""

    condition: str
    sun_el: float  # radians
    sun_az: float  # radians, (-pi, pi]
    turbidity: float
    albedo: float
    coverage: float
    cloud_seed: int
    cloud_scale: float  # plane units per noise tile
    cloud_offset: tuple[float, float]
    cloud_beta: float
    cloud_tau: float  # optical depth of a density-1 cloud toward the sun
    cloud_view_tau: float
    cloud_albedo: float
    cloud_forward: float  # weight of the sun's forward-scattering glow in the clouds
    hg_g: float
    preetham_w: float
    preetham_t: float
    sky_gain: tuple[float, float, float]
    sun_gain: float
    gradient: float
    haze: float
    overcast_level: float  # overcast horizontal illuminance relative to the clear sky + sun
    overcast_tint: tuple[float, float, float]
    cloud_soft: float = 0.6  # width of the density ramp above the coverage threshold (noise std units)
    sky_model: str = "hosek"  # "hosek" (training) or "cie" (the CIE general sky, reserved for the OOD sets)
    cie_type: int = 0  # CIE standard general sky type (1-15) when sky_model == "cie"
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        d = asdict(self)
        d["sun_el_deg"] = math.degrees(self.sun_el)
        d["sun_az_deg"] = math.degrees(self.sun_az)
        return d


def sun_vector(el: float, az: float) -> np.ndarray:
    """Unit vector toward the sun for elevation/azimuth (radians), SPEC §2.1."""
    return np.array([math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)])


SKY_MODELS = {"train": "hosek", "ood": "cie"}
"""The sky model of each data domain: training renders the Hosek–Wilkie sky (with a Preetham mix, clouds and CIE
overcast); the out-of-domain sets alone use the CIE standard general sky, whose luminance and colour training never
sees."""
CIE_TYPES = {"clear": (11, 12, 13, 14, 15), "partly": (7, 8, 9, 10), "overcast": (1, 2, 3, 4)}
"""CIE general sky types drawn for each condition of the OOD domain."""


def sample_sky(seed: int, lighting: int, condition: str | None = None, domain: str = "train") -> SkyParams:
    """Random lighting ``lighting`` of scene ``seed`` (deterministic). ``condition`` forces clear/partly/overcast;
    ``domain`` "ood" draws the reserved CIE sky model (:data:`SKY_MODELS`)."""
    if domain not in SKY_MODELS:
        raise ValueError(f"domain must be one of {sorted(SKY_MODELS)}, got {domain!r}")
    rng = np.random.default_rng([int(seed), 0x5C, int(lighting)])
    cond = condition or str(rng.choice(CONDITIONS, p=CONDITION_P))
    # sun elevation: uniform in sin(el) over [2°, 88°] mixed with uniform in el (more low suns)
    lo, hi = math.radians(SUN_EL_MIN_DEG), math.radians(SUN_EL_MAX_DEG)
    el = float(rng.uniform(lo, hi)) if rng.random() < 0.5 else float(math.asin(rng.uniform(math.sin(lo), math.sin(hi))))
    az = float(rng.uniform(-math.pi, math.pi))
    if cond == "clear":
        coverage = 0.0 if rng.random() < 0.4 else float(rng.uniform(0.02, 0.3))
    elif cond == "partly":
        coverage = float(rng.uniform(0.3, 0.85))
    else:
        coverage = 1.0
    p = SkyParams(
        condition=cond, sun_el=el, sun_az=az,
        turbidity=float(rng.uniform(1.7, 7.0) if cond != "overcast" else rng.uniform(3, 9)),
        albedo=float(rng.uniform(0.05, 0.4)),
        coverage=coverage, cloud_seed=int(rng.integers(0, 2**31 - 1)),
        cloud_scale=float(np.exp(rng.uniform(np.log(1.5), np.log(8.0)))),
        cloud_offset=(float(rng.uniform(0, 1)), float(rng.uniform(0, 1))),
        cloud_beta=float(rng.uniform(2.4, 3.4)),
        cloud_tau=float(rng.uniform(2.5, 8.0)),
        cloud_view_tau=float(rng.uniform(1.0, 5.0)),
        cloud_albedo=float(rng.uniform(0.6, 1.5)),
        cloud_forward=float(rng.uniform(0.1, 0.6)),
        hg_g=float(rng.uniform(0.5, 0.85)),
        preetham_w=float(rng.uniform(0.0, 0.7)) if rng.random() < 0.6 else 0.0,
        preetham_t=float(rng.uniform(2.0, 6.0)),
        sky_gain=tuple(float(x) for x in np.exp(rng.normal(0.0, 0.07, 3))),
        sun_gain=float(np.exp(rng.normal(0.0, 0.12))),
        gradient=float(rng.uniform(-0.4, 0.4)),
        haze=float(rng.uniform(0.0, 0.6)) if rng.random() < 0.5 else 0.0,
        overcast_level=float(np.exp(rng.uniform(np.log(0.12), np.log(0.5)))),
        overcast_tint=tuple(float(x) for x in np.exp(rng.normal(0.0, 0.04, 3))),
        cloud_soft=float(rng.uniform(0.4, 1.3)),
    )
    if domain == "ood":  # drawn after the training parameters, so a seed's other parameters do not change
        p.sky_model = SKY_MODELS["ood"]
        p.cie_type = int(rng.choice(CIE_TYPES[cond]))
        p.preetham_w = 0.0
    return p


# ------------------------------------------------------------------------------------------- grids

def envmap_directions(H: int, W: int) -> np.ndarray:
    """World (= lighting-frame) direction of every texel of an (H, W) envmap array, shape (H, W, 3)."""
    theta = np.arange(H) * math.pi / (H - 1)
    az = 2 * math.pi * (np.arange(W) + 0.5) / W
    T, A = np.meshgrid(theta, az, indexing="ij")
    st = np.sin(T)
    return np.stack([st * np.sin(A), st * np.cos(A), np.cos(T)], -1)


def envmap_lookup(env: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Bilinear radiance of an envmap array in directions d (*, 3), as Mitsuba's envmap evaluates it."""
    H, W, _ = env.shape
    d = np.asarray(d, np.float64)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    u = (np.arctan2(d[..., 0], d[..., 1]) / (2 * math.pi)) % 1.0
    v = np.arccos(np.clip(d[..., 2], -1, 1)) / math.pi
    x = u * W - 0.5
    y = v * (H - 1)
    x0 = np.floor(x).astype(np.int64)
    y0 = np.minimum(np.floor(y).astype(np.int64), H - 2)
    fx, fy = (x - x0)[..., None], (y - y0)[..., None]
    x0w, x1w = x0 % W, (x0 + 1) % W
    v00, v10 = env[y0, x0w], env[y0, x1w]
    v01, v11 = env[y0 + 1, x0w], env[y0 + 1, x1w]
    return (v00 * (1 - fx) + v10 * fx) * (1 - fy) + (v01 * (1 - fx) + v11 * fx) * fy


def dome(env: np.ndarray, ss: int = 4) -> np.ndarray:
    """The 128x32 sky dome (SPEC §2.2 rows 0..31) as the solid-angle average of the envmap per pixel
    (ss x ss subsamples uniform in azimuth and sin(elevation)); no sun. Shape (32, 128, 3) float32."""
    return latlong(env, 32, ss)


def latlong(env: np.ndarray, rows: int = 64, ss: int = 4) -> np.ndarray:
    """The first ``rows`` rows of SPEC's 64x128 grid sampled from the envmap (pixel solid-angle averages)."""
    r = np.arange(rows)[:, None] + (np.arange(ss)[None, :] + 0.5) / ss  # (rows, ss)
    c = np.arange(128)[:, None] + (np.arange(ss)[None, :] + 0.5) / ss
    z_top = np.cos(np.floor(r) * math.pi / 64)
    z_bot = np.cos((np.floor(r) + 1) * math.pi / 64)
    z = z_top + (r - np.floor(r)) * (z_bot - z_top)  # (rows, ss)
    az = c / 128 * 2 * math.pi - math.pi  # (128, ss)
    Z = z[:, None, :, None]
    A = az[None, :, None, :]
    cz = np.sqrt(np.clip(1 - Z ** 2, 0, 1))
    d = np.stack(np.broadcast_arrays(cz * np.sin(A), cz * np.cos(A), Z), -1)  # (rows, 128, ss, ss, 3)
    return envmap_lookup(env, d).mean(axis=(2, 3)).astype(np.float32)


# -------------------------------------------------------------------------------------- sky models

_XYZ2RGB = np.array([[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415], [0.0557, -0.2040, 1.0570]])


def preetham(d: np.ndarray, sun: np.ndarray, T: float) -> np.ndarray:
    """Preetham et al. 1999 clear sky (Perez distribution), linear sRGB in arbitrary units, (*, 3).

    Only its shape and colour are used (the caller rescales it); values below the horizon are those at
    the horizon.
    """
    cos_t = np.clip(d[..., 2], 0.02, 1.0)
    theta_s = math.acos(min(max(float(sun[2]), -1.0), 1.0))
    cos_g = np.clip((d * sun).sum(-1), -1, 1)
    gamma = np.arccos(cos_g)
    coef = {
        "Y": [(0.1787, -1.4630), (-0.3554, 0.4275), (-0.0227, 5.3251), (0.1206, -2.5771), (-0.0670, 0.3703)],
        "x": [(-0.0193, -0.2592), (-0.0665, 0.0008), (-0.0004, 0.2125), (-0.0641, -0.8989), (-0.0033, 0.0452)],
        "y": [(-0.0167, -0.2608), (-0.0950, 0.0092), (-0.0079, 0.2102), (-0.0441, -1.6537), (-0.0109, 0.0529)],
    }

    def perez(k, ct, g, cg):
        A, B, C, D, E = (a * T + b for a, b in coef[k])
        return (1 + A * np.exp(B / ct)) * (1 + C * np.exp(D * g) + E * cg ** 2)

    chi = (4.0 / 9.0 - T / 120.0) * (math.pi - 2 * theta_s)
    Yz = (4.0453 * T - 4.9710) * math.tan(chi) - 0.2155 * T + 2.4192
    t = theta_s
    xz = (T * T * (0.00166 * t ** 3 - 0.00375 * t ** 2 + 0.00209 * t) + T * (-0.02903 * t ** 3 + 0.06377 * t ** 2
          - 0.03202 * t + 0.00394) + (0.11693 * t ** 3 - 0.21196 * t ** 2 + 0.06052 * t + 0.25886))
    yz = (T * T * (0.00275 * t ** 3 - 0.00610 * t ** 2 + 0.00317 * t) + T * (-0.04214 * t ** 3 + 0.08970 * t ** 2
          - 0.04153 * t + 0.00516) + (0.15346 * t ** 3 - 0.26756 * t ** 2 + 0.06670 * t + 0.26688))
    out = {}
    for k, z in (("Y", Yz), ("x", xz), ("y", yz)):
        out[k] = z * perez(k, cos_t, gamma, cos_g) / perez(k, 1.0, theta_s, math.cos(theta_s))
    Y = np.maximum(out["Y"], 0.0)
    x, y = out["x"], np.maximum(out["y"], 1e-4)
    X = x / y * Y
    Z = (1 - x - y) / y * Y
    rgb = np.stack([X, Y, Z], -1) @ _XYZ2RGB.T
    return np.maximum(rgb, 0.0)


_CIE_ABCDE = {
    1: (4.0, -0.70, 0, -1.0, 0.00), 2: (4.0, -0.70, 2, -1.5, 0.15), 3: (1.1, -0.8, 0, -1.0, 0.00),
    4: (1.1, -0.8, 2, -1.5, 0.15), 5: (0.0, -1.0, 0, -1.0, 0.00), 6: (0.0, -1.0, 2, -1.5, 0.15),
    7: (0.0, -1.0, 5, -2.5, 0.30), 8: (0.0, -1.0, 10, -3.0, 0.45), 9: (-1.0, -0.55, 2, -1.5, 0.15),
    10: (-1.0, -0.55, 5, -2.5, 0.30), 11: (-1.0, -0.55, 10, -3.0, 0.45), 12: (-1.0, -0.32, 10, -3.0, 0.45),
    13: (-1.0, -0.32, 16, -3.0, 0.30), 14: (-1.0, -0.15, 16, -3.0, 0.30), 15: (-1.0, -0.15, 24, -2.8, 0.15),
}
"""(a, b, c, d, e) of the 15 CIE standard general skies (ISO 15469:2004 / CIE S 011/E:2003)."""


def cie_sky(d: np.ndarray, sun: np.ndarray, sky_type: int) -> np.ndarray:
    """CIE standard general sky: relative luminance in directions d (*, 3) (1 at the zenith), 0 below the horizon."""
    a, b, c, dd, e = _CIE_ABCDE[int(sky_type)]
    cz = np.clip(d[..., 2], 1e-3, 1.0)
    zs = math.acos(min(max(float(sun[2]), -1.0), 1.0))
    chi = np.arccos(np.clip((d * sun).sum(-1), -1, 1))

    def phi(cos_z):
        return 1 + a * np.exp(b / cos_z)

    def f(x):
        return 1 + c * (np.exp(dd * x) - math.exp(dd * math.pi / 2)) + e * np.cos(x) ** 2

    lum = f(chi) * phi(cz) / (f(np.float64(zs)) * phi(np.float64(1.0)))
    return np.where(d[..., 2] > 0, np.maximum(lum, 0.0), 0.0)


def cie_colour_sky(d: np.ndarray, sun: np.ndarray, sky_type: int) -> np.ndarray:
    """A coloured CIE sky (linear RGB, relative): the CIE luminance with a colour that runs from a deep zenith blue to
    a pale horizon and whitens toward the sun and with the type's turbidity (types 1-6 are grey)."""
    lum = cie_sky(d, sun, sky_type)
    el = np.clip(d[..., 2], 0, 1)
    clearness = 0.0 if sky_type <= 6 else (0.5 if sky_type <= 10 else 1.0)
    zen = np.array([0.32, 0.55, 1.0])
    hor = np.array([0.85, 0.9, 1.0])
    t = np.sqrt(el)[..., None]
    col = hor * (1 - t) + zen * t
    near_sun = np.exp(-np.arccos(np.clip((d * sun).sum(-1), -1, 1)) / 0.35)[..., None]
    col = col * (1 - near_sun) + np.array([1.0, 0.97, 0.92]) * near_sun
    col = np.ones(3) * (1 - clearness) + col * clearness
    col = col / _lum(col)[..., None]
    return lum[..., None] * col


def _hg(cos_g, g):
    return (1 - g * g) / (4 * math.pi * np.power(1 + g * g - 2 * g * cos_g, 1.5))


def _noise_grid(seed: int, beta: float, res: int = 512) -> np.ndarray:
    rng = np.random.default_rng([seed, 0xC10])
    h, w = res, res
    fy = np.fft.fftfreq(h)[:, None] * h
    fx = np.fft.rfftfreq(w)[None, :] * w
    f = np.sqrt(fx ** 2 + fy ** 2)
    amp = np.where(f >= 1.0, np.maximum(f, 1e-6) ** (-beta / 2), 0.0)
    spec = (rng.standard_normal((h, w // 2 + 1)) + 1j * rng.standard_normal((h, w // 2 + 1))) * amp
    n = np.fft.irfft2(spec, s=(h, w))
    return ((n - n.mean()) / n.std()).astype(np.float32)


def _sample_grid(g: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear periodic sample of a square grid at tile coordinates (x, y) (1 unit = one tile)."""
    n = g.shape[0]
    x = (x % 1.0) * n
    y = (y % 1.0) * n
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = x - x0, y - y0
    x0, y0 = x0 % n, y0 % n
    x1, y1 = (x0 + 1) % n, (y0 + 1) % n
    return (g[y0, x0] * (1 - fx) + g[y0, x1] * fx) * (1 - fy) + (g[y1, x0] * (1 - fx) + g[y1, x1] * fx) * fy


def _cloud_density(p: SkyParams, d: np.ndarray, grid: np.ndarray, thr: float) -> np.ndarray:
    """Cloud density in [0, 1] along directions d (*, 3) (0 below the horizon)."""
    z = np.clip(d[..., 2], 0.0, 1.0)
    k = 1.0 / (z + 0.08)
    x = d[..., 0] * k / p.cloud_scale + p.cloud_offset[0]
    y = d[..., 1] * k / p.cloud_scale + p.cloud_offset[1]
    n = _sample_grid(grid, x, y)
    # fade detail toward the horizon (it would alias) to the noise mean
    fade = np.clip(z / 0.15, 0.0, 1.0)
    n = n * (0.35 + 0.65 * fade)
    x = np.clip((n - thr) / p.cloud_soft, 0.0, 1.0)
    dens = x * x * (3 - 2 * x)  # smoothstep: soft cloud edges
    return np.where(d[..., 2] > 0, dens, 0.0)


def _lum(rgb):
    return 0.2126 * rgb[..., 0] + 0.7152 * rgb[..., 1] + 0.0722 * rgb[..., 2]


def compose(p: SkyParams, dirs: np.ndarray, hw: np.ndarray, sun_irr_hw: np.ndarray, solid: np.ndarray | None = None):
    """Build the final sky radiance on a direction grid.

    Args:
        p: the lighting parameters.
        dirs: (H, W, 3) unit directions (the envmap grid of :func:`envmap_directions`).
        hw: (H, W, 3) Hosek–Wilkie clear-sky radiance on that grid (0 below the horizon).
        sun_irr_hw: (3,) Hosek–Wilkie solar irradiance at normal incidence (unattenuated).
        solid: (H, W) solid angle weights of the grid (default: from the envmap's theta spacing).

    Returns:
        dict with ``env`` (H, W, 3) float32 radiance, ``sun_irradiance`` (3,) after cloud (0 when not
        sunny), ``sunny`` (bool), ``sun_transmittance`` (float), ``horizontal_illuminance`` (float).
    """
    H, W, _ = dirs.shape
    if solid is None:
        st = np.sin(np.arange(H) * math.pi / (H - 1))
        solid = np.repeat((st * (math.pi / (H - 1)) * (2 * math.pi / W))[:, None], W, 1)
    s = sun_vector(p.sun_el, p.sun_az)
    up = dirs[..., 2] > 0
    cos_g = np.clip((dirs * s).sum(-1), -1, 1)
    sky = np.clip(hw.astype(np.float64), 0.0, None)  # the RGB fit of the spectral model dips below 0 near the horizon
    sky[~up] = 0
    w_up = solid * up
    mean_lum = float((_lum(sky) * w_up).sum() / max(w_up.sum(), 1e-9))
    if p.sky_model == "cie":  # the CIE sky's shape and colour at the Hosek–Wilkie sky's mean luminance
        cie = cie_colour_sky(dirs, s, p.cie_type)
        sky = cie * (mean_lum / max(float((_lum(cie) * w_up).sum() / max(w_up.sum(), 1e-9)), 1e-9))
    # second model
    if p.preetham_w > 0:
        pr = preetham(dirs, s, p.preetham_t)
        pl = float((_lum(pr) * w_up).sum() / max(w_up.sum(), 1e-9))
        pr *= mean_lum / max(pl, 1e-9)
        sky = (1 - p.preetham_w) * sky + p.preetham_w * pr
    # gradient and haze, colour
    el = np.arcsin(np.clip(dirs[..., 2], -1, 1))
    sky *= (1 + p.gradient * (np.sin(np.clip(el, 0, None)) - 0.3))[..., None]
    if p.haze > 0:
        hz = np.exp(-np.clip(el, 0, None) / 0.1)[..., None] * p.haze * mean_lum * 1.3
        sky += hz
    sky *= np.asarray(p.sky_gain)[None, None, :]
    sky[~up] = 0
    # a sun a few degrees above the horizon is so red that its RGB irradiance has a negative blue (measured: -0.4 % of
    # red at 2.2 deg); light cannot be negative, and a negative sun darkens the renders' shadows below 0
    sun_e = np.clip(np.asarray(sun_irr_hw, np.float64), 0.0, None) * p.sun_gain
    e_sky_h = float((_lum(sky) * dirs[..., 2].clip(0) * solid).sum())
    e_sun_h = float(_lum(sun_e) * max(s[2], 0.0))
    # clouds
    trans = 1.0
    if p.condition == "overcast":
        grid = _noise_grid(p.cloud_seed, p.cloud_beta)
        eh = p.overcast_level * (e_sky_h + e_sun_h)
        lz = 9.0 * eh / (7.0 * math.pi)
        zc = np.clip(dirs[..., 2], 0, 1)
        k = 1.0 / (zc + 0.08)
        mod = _sample_grid(grid, dirs[..., 0] * k / p.cloud_scale, dirs[..., 1] * k / p.cloud_scale)
        if p.sky_model == "cie":  # the CIE type's gradation at the same horizontal illuminance
            shape = cie_sky(dirs, s, p.cie_type)
            e_shape = float((shape * dirs[..., 2].clip(0) * solid).sum())
            prof = shape * (eh / max(e_shape, 1e-9)) * np.exp(0.18 * mod * np.clip(zc / 0.15, 0, 1))
        else:
            prof = lz * (1 + 2 * zc) / 3 * np.exp(0.18 * mod * np.clip(zc / 0.15, 0, 1))
        glow = 1 + 0.6 * p.cloud_forward * _hg(cos_g, 0.3) * 4 * math.pi / 3
        sky = prof[..., None] * glow[..., None] * np.asarray(p.overcast_tint)[None, None, :]
        sky[~up] = 0
        trans = 0.0
    elif p.coverage > 0:
        grid = _noise_grid(p.cloud_seed, p.cloud_beta)
        thr = float(np.quantile(grid, 1.0 - p.coverage))
        off = p.cloud_offset
        if p.condition == "clear":  # keep the sun in a gap: move the cloud field until it is
            rng = np.random.default_rng([p.cloud_seed, 7])
            for _ in range(40):
                t = math.exp(-p.cloud_tau * float(_cloud_density(p, s[None], grid, thr)[0]))
                if t >= 0.6:
                    break
                p.cloud_offset = (float(rng.uniform(0, 1)), float(rng.uniform(0, 1)))
            else:
                p.coverage = 0.0
            off = p.cloud_offset
        dens = _cloud_density(p, dirs, grid, thr) if p.coverage > 0 else np.zeros(dirs.shape[:2])
        d_sun = float(_cloud_density(p, s[None], grid, thr)[0]) if p.coverage > 0 else 0.0
        trans = math.exp(-p.cloud_tau * d_sun)
        alpha = 1 - np.exp(-p.cloud_view_tau * dens)
        base = p.cloud_albedo * (e_sky_h + e_sun_h * trans ** 0.5 * 0.6 + 0.4 * e_sun_h) / math.pi
        base = base * (1 - 0.55 * dens) * (0.7 + 0.3 * np.clip(dirs[..., 2], 0, 1))
        fwd = p.cloud_forward * _hg(cos_g, p.hg_g) * (1 - 0.7 * dens)
        lc = base[..., None] * np.ones(3) + fwd[..., None] * sun_e[None, None, :] * (0.4 + 0.6 * trans)
        lc *= np.asarray(p.sky_gain)[None, None, :] ** 0.5
        sky = sky * (1 - alpha[..., None]) + lc * alpha[..., None]
        sky[~up] = 0
        p.cloud_offset = off
    sunny = bool(p.condition != "overcast" and p.sun_el > 0 and trans >= SUNNY_MIN_TRANSMITTANCE)
    sun_irr = sun_e * trans if sunny else np.zeros(3)
    # below the horizon: diffuse ground bounce
    e_tot = e_sky_h + float(_lum(sun_irr) * max(s[2], 0.0))
    ground = p.albedo * e_tot / math.pi
    sky[~up] = ground
    return {"env": sky.astype(np.float32), "sun_irradiance": sun_irr.astype(np.float64), "sunny": sunny,
            "sun_transmittance": float(trans), "sun_direction": s,
            "horizontal_illuminance": float(e_tot + 0.0), "sky_horizontal_illuminance": e_sky_h}
