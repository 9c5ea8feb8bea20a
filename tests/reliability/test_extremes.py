"""Numerical extremes (issue 7): every HDR function and every decoder output stays finite and sensible.

HDR values 0, 1e-8, 1, H_max and 1e6 go through tone mapping, EXR files (float32 exact; float16 clamped to 65504,
never inf), SH projection, the two sun-energy integrals (``LightingModel.sun_light`` of the service and
``model.eval.metrics.sun_energy`` of the evaluation) and the previews. Codes from 0 to 3e38 (clamped to ±1e6 by
the facade), suns at the horizon, the zenith and the ±180° seam, black, white and saturated photos and pixels at
the four corners go through the decoders and ``LightingModel.estimate`` of both the shipped weights and a random
``tiny`` model. Last, bfloat16 autocast is compared with float32 on the same inputs (tolerances in BF16_TOLERANCE).
"""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch
from PIL import Image

from model.eval.metrics import sun_energy
from model.exr import HALF_MAX, exr_bytes, exr_from_bytes
from model.facade import CODE_LIMIT, SUN_IRRADIANCE_MAX, DomeParts, LightingModel
from model.lighting.frame import elaz_to_dir
from model.lighting.panorama import DOME_H, PANO_H, PANO_W
from model.lighting.sh import project_sh, sh_irradiance, sh_to_threejs
from model.lighting.sun import splat_sun, sun_energy_of, sun_mask, sun_patch_scale
from model.lighting.tonemap import H_MAX, T_MAX, display_tonemap, inverse_tonemap, tonemap
from model.runtime import autocast
from service.encoding import exr_of
from service.previews import panorama_png, sphere_png

HDR_VALUES = [0.0, 1e-8, 1.0, H_MAX, 1e6]
"""The HDR values of the issue: zero, tiny, the photo's white, the network clamp, far beyond it."""
CODE_VALUES = [0.0, 1e-8, 1.0, -1.0, 1e6, -1e6, 3e38]
"""Code magnitudes: 3e38 is legal JSON and float32, and is clamped to CODE_LIMIT before decoding."""
SUNS_DEG = [(0.0, 0.0), (90.0, 0.0), (45.0, 180.0), (45.0, -180.0), (0.0, 180.0), (90.0, -180.0), (30.0, 179.99)]
"""(elevation, azimuth): horizon, zenith, both sides of the seam, and just before it."""
P_BOUND = 2 * H_MAX
"""Decoded radiance is at most 2 H_max: P_global = P_sky (1 - M_sun) + P_sun, each clamped to H_max."""


def p_bound(m: LightingModel) -> float:
    """P_BOUND, times the largest sun-patch scale (Omega(row 16) / Omega(row 0), about 29.5) for a model whose D_sun
    patch is solid-angle-normalised: a sun of the clamped patch value near the zenith is that much brighter per pixel
    (the same irradiance over a smaller pixel), as the ground-truth splat is (SPEC §2.2)."""
    if not m.cfg.global_ae.sun_solid_angle_norm:
        return P_BOUND
    return P_BOUND * float(sun_patch_scale(dir_of(90.0, 0.0)).max())

BF16_TOLERANCE = {
    # model: (mean |dT|, 99th percentile |dT|) between bf16 autocast and float32 decoders/estimate, in the network's
    # log space T = ln(1 + 16 H)/ln 17 (T = 1 at H = 1, T_max = 4.5). Measured on an AVX512-BF16 Xeon: shipped
    # 0.005-0.013 mean, 0.03-0.04 p99; random tiny 0.04-0.05 mean, 0.25-0.29 p99 (random weights amplify rounding).
    "shipped": (0.03, 0.15),
    "tiny": (0.1, 0.5),
}
"""Tolerances of bf16 against float32 (about 3x the measured differences)."""
BF16_SILHOUETTE_P99 = 0.05
BF16_SUN_DEG = 2.0
"""Sun-direction drift allowed where float32's estimate is decisive (see :func:`decisive`). Where the distribution
is flat, its argmax cell (SPEC §2.3's refinement starts from it) may flip between near-tied cells under any
rounding: there the distribution itself must stay close (BF16_SUN_TV)."""
BF16_SUN_TV = 0.1
BF16_NO_SUN_PROB = 0.03


def pano(value: float, height: int = PANO_H) -> torch.Tensor:
    """A constant (1, 3, height, 128) panorama."""
    return torch.full((1, 3, height, PANO_W), float(value))


def finite(*tensors: torch.Tensor) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in tensors)


@pytest.fixture(scope="module")
def shipped() -> LightingModel:
    """The shipped weights, loaded once for this module."""
    return LightingModel.load()


@pytest.fixture(scope="module", params=["tiny", "shipped"])
def model(request, tiny_model, shipped) -> LightingModel:
    """Both models in turn (the tiny one is the session's random model of tests/conftest.py)."""
    return tiny_model if request.param == "tiny" else shipped


# ------------------------------------------------------------------------------------------------ HDR functions
@pytest.mark.parametrize("H", HDR_VALUES)
class TestHDRValues:
    def test_tonemap_roundtrip(self, H):
        """T in [0, T_max]; the inverse recovers H up to the clamp, in float32 and bfloat16."""
        x = torch.tensor([H])
        T = tonemap(x)
        assert finite(T) and 0.0 <= T.item() <= T_MAX
        assert inverse_tonemap(T).item() == pytest.approx(min(H, H_MAX), rel=1e-4, abs=1e-9)
        T16 = tonemap(x.bfloat16())
        assert finite(T16) and abs(T16.float().item() - T.item()) <= 0.02  # bf16 keeps 8 bits of mantissa
        assert finite(tonemap(x, clamp=False), inverse_tonemap(tonemap(x, clamp=False), clamp=False))

    def test_display_tonemap(self, H):
        d = display_tonemap(torch.tensor([H]))
        assert finite(d) and 0.0 <= d.item() <= 1.0

    def test_exr_float32_is_exact(self, H):
        rgb = np.full((4, 8, 3), H, dtype=np.float32)
        np.testing.assert_array_equal(exr_from_bytes(exr_bytes(rgb)), rgb)

    def test_exr_half_clamps_instead_of_inf(self, H):
        back = exr_from_bytes(exr_bytes(np.full((4, 8, 3), H, dtype=np.float32), half=True))
        assert np.isfinite(back).all()
        np.testing.assert_allclose(back, min(H, HALF_MAX), rtol=1e-3, atol=1e-7)

    def test_sh_projection(self, H):
        """A constant panorama has only the DC term, H sqrt(4 pi), and irradiance pi H (sky dome: half of it)."""
        L = project_sh(pano(H).double())
        assert finite(L) and L[0, 0, 0].item() == pytest.approx(H * math.sqrt(4 * math.pi), rel=1e-6, abs=1e-12)
        assert L[0, 1:].abs().max().item() <= 1e-3 * max(H, 1e-30)
        E = sh_irradiance(L, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
        assert E[0, 0].item() == pytest.approx(math.pi * H, rel=1e-3, abs=1e-12)
        Ld = project_sh(pano(H, DOME_H).double())
        assert finite(Ld, sh_to_threejs(Ld)) and Ld[0, 0, 0].item() == pytest.approx(L[0, 0, 0].item() / 2, rel=1e-9)

    @pytest.mark.parametrize("background", [0.0, 1.0, H_MAX])
    def test_sun_energy(self, H, background, tiny_model):
        """A splatted sun of irradiance H over a constant sky: both integrals give back H, finite and >= 0."""
        d = elaz_to_dir(torch.tensor([math.radians(40.0)]), torch.tensor([math.radians(-60.0)]))
        E = torch.full((1, 3), H)
        M = sun_mask(d)
        P_sky = pano(background, DOME_H)
        P_sun = splat_sun(P_sky * M, d, E)
        dome = DomeParts(P_sky=P_sky, P_sun=P_sun, M_sun=M, P_global=P_sky * (1 - M) + P_sun)
        E_service = tiny_model.sun_light(dome)
        E_eval = sun_energy(dome.P_global, d)
        for got in (E_service, E_eval):
            assert finite(got) and (got >= 0).all()
            torch.testing.assert_close(got, E, rtol=1e-3, atol=1e-3 * (1 + background))

    def test_previews(self, H):
        """Tone-mapped panorama and relit sphere PNGs of a constant panorama decode and are not empty."""
        P = pano(H)[0]
        P[:, 10, 40] = 1e6  # a sun pixel on top
        for data, size in ((panorama_png(P), (PANO_W, PANO_H)), (sphere_png(P), (64, 64))):
            assert Image.open(io.BytesIO(data)).size == size


@pytest.mark.parametrize("half", [False, True])
def test_exr_of_sanitises_non_finite(half):
    """The service's EXR encoder: NaN -> 0, +inf -> the largest finite value of the file's type."""
    P = torch.tensor([0.0, 1e6, float("inf"), float("nan"), -float("inf"), 70000.0]).view(1, 1, 6).expand(3, 1, 6)
    back = exr_from_bytes(exr_of(P, half=half))[0, :, 0]
    assert np.isfinite(back).all()
    top = HALF_MAX if half else np.finfo(np.float32).max
    np.testing.assert_allclose(back, [0.0, min(1e6, top), top, 0.0, -top, min(70000.0, top)], rtol=1e-3)


# ------------------------------------------------------------------------------------------------ decoders
def dir_of(el_deg: float, az_deg: float) -> torch.Tensor:
    return elaz_to_dir(torch.tensor([math.radians(el_deg)]), torch.tensor([math.radians(az_deg)]))


def decode_all(m: LightingModel, z_sky, z_sun, z_local, d) -> tuple[DomeParts, torch.Tensor, ...]:
    """Dome, local panoramas, silhouettes and sun irradiance of codes under sun directions d (or None)."""
    n = z_sky.shape[0]
    dome = m.decode_dome(z_sky, z_sun, d)
    P, M_sil = m.render_local(z_local, z_sky, z_sun, d, dome=dome)
    E = m.sun_light(dome)
    return dome, P, M_sil, E


def assert_sensible(dome: DomeParts, P: torch.Tensor, M_sil: torch.Tensor, E: torch.Tensor | None = None,
                    bound: float = P_BOUND) -> None:
    """Finite, non-negative, radiance below ``bound`` (2 H_max; see p_bound) apart from the sun splat, silhouettes in
    [0, 1], masks of zeros and ones, E >= 0. The sky alone stays below 2 H_max in any case. The sun (SPEC §2.3) is a
    splat of the sun's irradiance over at most a few pixels, so its radiance is bounded by its energy, not by H_max:
    given E (from sun_light), the splat's energy is E."""
    E_given = E is not None
    E = torch.zeros(1, 3) if E is None else E
    assert finite(dome.P_sky, dome.P_sun, dome.P_global, P, M_sil, E)
    assert dome.P_sky.min().item() >= 0.0 and dome.P_sky.max().item() <= P_BOUND * (1 + 1e-6)
    assert dome.P_sun.min().item() >= 0.0
    if E_given:
        torch.testing.assert_close(sun_energy_of(dome.P_sun), E, rtol=1e-3, atol=1e-6)
    sun_max = dome.P_sun.max().item() if dome.P_sun.numel() else 0.0
    for t in (dome.P_global, P):
        assert t.min().item() >= 0.0 and t.max().item() <= (bound + sun_max) * (1 + 1e-6)
    assert 0.0 <= M_sil.min().item() and M_sil.max().item() <= 1.0
    assert set(dome.M_sun.unique().tolist()) <= {0.0, 1.0}
    assert (E >= 0).all()


@pytest.mark.parametrize("value", CODE_VALUES)
def test_codes_of_any_magnitude(model, value):
    """Every code kind at the value (and each alone, the others zero) decodes to sensible panoramas."""
    d = dir_of(35.0, 20.0).expand(4, 3)
    z = [torch.zeros(4, n) for n in (16, 45, 64)]
    for k in range(3):
        z[k][k] = value  # row k: only that code is extreme
        z[k][3] = value  # row 3: all of them
    assert_sensible(*decode_all(model, *z, d), bound=p_bound(model))


def test_huge_codes_are_clamped(model):
    """Beyond CODE_LIMIT a code decodes as CODE_LIMIT (without the clamp, 3e38 overflowed the decoders into NaN)."""
    d = dir_of(35.0, 20.0)
    (dome_a, *rest_a), (dome_b, *rest_b) = (decode_all(model, *[torch.full((1, n), v) for n in (16, 45, 64)], d)
                                            for v in (3e38, CODE_LIMIT))
    for x, y in zip([dome_a.P_global, *rest_a], [dome_b.P_global, *rest_b]):
        torch.testing.assert_close(x, y)


@pytest.mark.parametrize("el, az", SUNS_DEG)
def test_sun_positions(model, el, az):
    """Suns at the horizon, the zenith and on the azimuth seam draw a mask and decode sensibly.

    The 8x8 patch keeps its 8 columns everywhere (wrapping at the seam) and at least 4 of its rows (clipped at the
    zenith and at the horizon). At ±180° float32 rounding puts the sun's pixel in column 0 or 127 (the seam is a
    pixel boundary); either way the patch straddles the seam. At the zenith its azimuth is arbitrary.
    """
    g = torch.Generator().manual_seed(3)
    z = [torch.randn(1, n, generator=g) for n in (16, 45, 64)]
    parts = decode_all(model, *z, dir_of(el, az))
    assert_sensible(*parts, bound=p_bound(model))
    mask = parts[0].M_sun[0, 0]
    cols = mask.sum(0).nonzero().flatten().tolist()
    assert len(cols) == 8 and len(mask.sum(1).nonzero()) >= 4
    if abs(az) >= 179.99 and el < 87.0:
        assert 0 in cols and PANO_W - 1 in cols


def test_no_sun_and_set_sun(model):
    """No sun direction, or a sun below the horizon, gives no sun patch and zero sun irradiance."""
    z = [torch.zeros(2, n) for n in (16, 45, 64)]
    for d in (None, torch.cat([dir_of(-5.0, 0.0), dir_of(-90.0, 180.0)])):
        dome, P, M_sil, E = decode_all(model, *z, d)
        assert_sensible(dome, P, M_sil, E, bound=p_bound(model))
        assert dome.M_sun.sum().item() == 0 and E.abs().max().item() == 0.0


@pytest.mark.parametrize("E", [0.0, 1e-6, 1.0, 1e3, SUN_IRRADIANCE_MAX])
@pytest.mark.parametrize("el, az", [(0.2, 0.0), (45.0, 180.0), (89.9, -30.0)])
def test_sun_irradiance_of_any_allowed_size(model, E, el, az):
    """A given sun irradiance, from none to the largest accepted, at the horizon, the seam and the zenith: the sun
    splat carries it (so does the engine light), and the dome, the local panoramas, SH and previews stay finite."""
    g = torch.Generator().manual_seed(4)
    z_sky, z_sun, z_local = (torch.randn(1, n, generator=g) for n in (16, 45, 64))
    d = dir_of(el, az)
    dome = model.decode_dome(z_sky, z_sun, d, None, torch.tensor([E]))
    P, M_sil = model.render_local(z_local, z_sky, z_sun, d, dome=dome)
    light = model.sun_light(dome)
    assert finite(dome.P_global, P, M_sil, light) and dome.P_global.min() >= 0 and P.min() >= 0 and (light >= 0).all()
    assert float(sun_energy_of(dome.P_sun).mean()) == pytest.approx(E, rel=1e-4, abs=1e-9)
    assert float(light.mean()) == pytest.approx(E, rel=1e-2, abs=1e-9)
    assert finite(project_sh(P[0]), tonemap(dome.P_global))
    Image.open(io.BytesIO(panorama_png(dome.P_global[0]))).load()


@pytest.mark.parametrize("H", HDR_VALUES)
def test_encoders_on_constant_panoramas(model, H):
    """The autoencoders' encoders take T = tonemap(H) of any constant panorama to finite codes."""
    for enc, height in ((model.sky_encoder, DOME_H), (model.sun_encoder, DOME_H), (model.local_encoder, PANO_H)):
        with torch.no_grad():
            assert finite(enc(tonemap(pano(H, height))))


# ------------------------------------------------------------------------------------------------ photos
def extreme_photos() -> torch.Tensor:
    """(6, 3, 240, 320): black, white, saturated red, saturated blue sky over white ground, blown-out half,
    and random noise."""
    x = torch.zeros(6, 3, 240, 320)
    x[1] = 1.0
    x[2, 0] = 1.0
    x[3, 2, :120] = 1.0
    x[3, :, 120:] = 1.0
    x[4, :, :, 160:] = 1.0
    x[4, :, :, :160] = 0.2
    x[5] = torch.rand(3, 240, 320, generator=torch.Generator().manual_seed(5))
    return x


CORNERS_NET = torch.tensor([[-0.5, -0.5], [319.5, -0.5], [-0.5, 239.5], [319.5, 239.5], [160.0, 120.0]])
"""The four corners of the network grid (and the centre)."""


@pytest.fixture(scope="module")
def estimates(model) -> dict:
    """``estimate`` of the extreme photos at the corners, once per model."""
    return model.estimate(extreme_photos(), CORNERS_NET)


def test_estimate_global(estimates):
    g = estimates["global"]
    assert finite(g.z_sky, g.z_sun, g.sun_probs, g.sun_dir, g.sun_el, g.sun_az)
    torch.testing.assert_close(g.sun_probs.sum(1), torch.ones(6))
    torch.testing.assert_close(torch.linalg.vector_norm(g.sun_dir, dim=1), torch.ones(6))
    assert ((0 <= g.no_sun_prob) & (g.no_sun_prob <= 1)).all()


def test_estimate_panoramas(model, estimates):
    B, N = estimates["P_local"].shape[:2]
    assert (B, N) == (6, CORNERS_NET.shape[0])
    assert_sensible(estimates["dome"], estimates["P_local"].flatten(0, 1), estimates["M_sil"].flatten(0, 1),
                    bound=p_bound(model))


def test_estimate_pixels(estimates):
    loc = estimates["local"]
    assert finite(loc.z_local, loc.sun_visibility)
    assert ((0 <= loc.sun_visibility) & (loc.sun_visibility <= 1)).all()
    assert all(c in ("lit", "shadowed", "uncertain") for row in loc.visibility_class for c in row)


def test_estimate_sun_light(model, estimates):
    g, dome = estimates["global"], estimates["dome"]
    E = model.sun_light(dome, g.has_sun)
    assert finite(E) and (E >= 0).all() and (E[~g.has_sun] == 0).all()


def test_estimate_rejects_non_finite_photo(model):
    x = torch.zeros(1, 3, 240, 320)
    x[0, 1, 5, 5] = float("nan")
    with pytest.raises(ValueError, match="image: contains NaN"):
        model.encode(x)


def test_out_of_range_photo_is_clamped(model):
    """Values outside [0, 1] (a float image from a careless caller) are clamped, not propagated."""
    a = model.estimate(torch.full((1, 3, 240, 320), 1e6), CORNERS_NET[:1])
    b = model.estimate(torch.ones(1, 3, 240, 320), CORNERS_NET[:1])
    torch.testing.assert_close(a["P_local"], b["P_local"])


# ------------------------------------------------------------------------------------------------ bfloat16
def log_diff(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """|T(a) - T(b)| per value, in the network's log space."""
    return (tonemap(a.float()) - tonemap(b.float())).abs().flatten()


def angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.rad2deg(torch.arccos((a * b).sum(-1).clamp(-1, 1)))


@pytest.fixture(scope="module")
def bf16_pair(model) -> tuple[dict, dict, str]:
    """estimate of one street-like photo (+ decoders on random codes) in float32 and under bf16 autocast."""
    name = "tiny" if model.preset == "tiny" else "shipped"
    g = torch.Generator().manual_seed(11)
    photo = torch.rand(1, 3, 240, 320, generator=g) * 0.3
    photo[:, :, :100] += torch.tensor([0.4, 0.55, 0.7]).view(1, 3, 1, 1)
    z = [torch.randn(4, n, generator=g) for n in (16, 45, 64)]
    d = torch.nn.functional.normalize(torch.tensor([[0, 0.5, 0.8], [0.3, 0.3, 0.1], [-1, 0, 0.01], [0, 0, 1.0]]), dim=1)

    def run() -> dict:
        out = model.estimate(photo, CORNERS_NET)
        dome, P, M_sil, _ = decode_all(model, *z, d)
        return {**out, "codes_dome": dome.P_global, "codes_local": P, "codes_sil": M_sil}

    ref = run()
    with autocast("bf16"):
        low = run()
    return ref, low, name


def decisive(probs: torch.Tensor, margin: float = 0.05) -> torch.Tensor:
    """(B,) True where the top sun cell beats every cell outside its 3×3 neighbourhood by ``margin``."""
    from model.lighting.sun import SUN_COLS, SUN_ROWS

    p = probs[:, :SUN_ROWS * SUN_COLS].float().reshape(-1, SUN_ROWS, SUN_COLS)
    out = []
    for q in p:
        k = int(q.argmax())
        i, j = divmod(k, SUN_COLS)
        rest = q.clone()
        rest[max(i - 1, 0):i + 2, [(j + d) % SUN_COLS for d in (-1, 0, 1)]] = 0
        out.append(bool(q[i, j] - rest.max() >= margin))
    return torch.tensor(out)


@pytest.mark.parametrize("key", ["codes_dome", "codes_local", "P_local"])
def test_bf16_panoramas_within_tolerance(bf16_pair, key):
    ref, low, name = bf16_pair
    mean_tol, p99_tol = BF16_TOLERANCE[name]
    if key == "P_local":  # the estimate's dome too: its sky always, the sun where its position is decisive
        assert log_diff(ref["dome"].P_sky, low["dome"].P_sky).mean().item() <= mean_tol
        if decisive(ref["global"].sun_probs).all():
            assert log_diff(ref["dome"].P_global, low["dome"].P_global).mean().item() <= mean_tol
    assert finite(low[key])
    e = log_diff(ref[key], low[key])
    assert e.mean().item() <= mean_tol, f"mean |dT| {e.mean().item():.4f} > {mean_tol}"
    assert torch.quantile(e, 0.99).item() <= p99_tol, f"p99 |dT| {torch.quantile(e, 0.99).item():.4f} > {p99_tol}"


def test_bf16_silhouettes_and_sun(bf16_pair):
    ref, low, _ = bf16_pair
    assert torch.quantile((ref["codes_sil"] - low["codes_sil"].float()).abs().flatten(), 0.99) <= BF16_SILHOUETTE_P99
    g_ref, g_low = ref["global"], low["global"]
    assert finite(g_low.z_sky, g_low.z_sun, g_low.sun_dir)
    p_ref, p_low = g_ref.sun_probs.float(), g_low.sun_probs.float()
    assert 0.5 * (p_ref - p_low).abs().sum(-1).max().item() <= BF16_SUN_TV
    sure = decisive(p_ref)
    if sure.any():
        assert angle_deg(g_ref.sun_dir[sure], g_low.sun_dir[sure]).max().item() <= BF16_SUN_DEG
    assert (g_ref.no_sun_prob - g_low.no_sun_prob).abs().max().item() <= BF16_NO_SUN_PROB


def test_decisive_separates_peaked_from_flat():
    flat = torch.full((1, 257), 1 / 257)
    peaked = torch.full((1, 257), 0.1 / 256)
    peaked[0, 40] = 0.9
    near_tie = torch.full((1, 257), 0.0)
    near_tie[0, 40], near_tie[0, 200] = 0.5, 0.48  # two distant cells
    neighbours = torch.full((1, 257), 0.0)
    neighbours[0, 40], neighbours[0, 41] = 0.5, 0.49  # a tie inside the 3x3 window is harmless
    assert decisive(torch.cat([flat, peaked, near_tie, neighbours])).tolist() == [False, True, False, True]
