"""The sun in every panorama agrees with the point's verdict and the reported sun (SPEC §2.3), over HTTP on the
shipped weights.

The photo, ``tests/data/sunny_2000626.jpg``, is one the project rendered itself: ``python -m model.synth generate
--seeds 2000626:2000627 --lightings 1`` (generator 0.4.0, default quality: denoised; a clear sky; scene seed outside
every reserved split), ``image.png`` saved as JPEG quality 92. On the shipped weights it has a sun and lit, shadowed
and uncertain points.

Sun energy in a panorama P: ``sum (P - P0) * Omega`` with P0 the same panorama composed with the sun's weight 0
(``/v1/render`` with the same codes and ``sun_weight: [0]``); its centroid is the energy-weighted mean direction of
``P - P0``. The reference is ``global.sun_irradiance`` (a render's ``sun_irradiance``).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from model.facade import DEFAULT_WEIGHTS

PHOTO = Path(__file__).resolve().parents[1] / "data" / "sunny_2000626.jpg"
PIXELS = [[10, 108], [85, 108], [10, 192], [85, 192], [160, 192], [235, 150]]
"""Points of the photo (upload coordinates): on the shipped weights uncertain, shadowed and lit ones."""

pytestmark = pytest.mark.skipif(not (DEFAULT_WEIGHTS.is_file() and PHOTO.is_file()),
                                reason="shipped weights or the test photo not present")


def _omega(height: int) -> np.ndarray:
    r = np.arange(height, dtype=np.float64)
    top = np.pi / 2 - r * np.pi / 64
    return (2 * np.pi / 128) * (np.sin(top) - np.sin(top - np.pi / 64))  # (height,) per row


def _dirs(height: int) -> np.ndarray:
    el = np.pi / 2 - (np.arange(height) + 0.5) / 64 * np.pi
    az = (np.arange(128) + 0.5) / 128 * 2 * np.pi - np.pi
    el, az = np.meshgrid(el, az, indexing="ij")
    return np.stack([np.cos(el) * np.sin(az), np.cos(el) * np.cos(az), np.sin(el)], -1)


def sun_energy(P: np.ndarray, P0: np.ndarray) -> float:
    """Mean-RGB ``sum (P - P0) * Omega`` of (H, 128, 3) panoramas."""
    D = (P.astype(np.float64) - P0.astype(np.float64)).mean(-1)
    return float((D * _omega(P.shape[0])[:, None]).sum())


def centroid_error_deg(P: np.ndarray, P0: np.ndarray, direction) -> float:
    D = (P.astype(np.float64) - P0.astype(np.float64)).mean(-1) * _omega(P.shape[0])[:, None]
    v = (D[..., None] * _dirs(P.shape[0])).sum((0, 1))
    d = np.asarray(direction, np.float64)
    return math.degrees(math.atan2(np.linalg.norm(np.cross(v, d)), float(v @ d)))


@pytest.fixture(scope="module")
def shipped():
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings

    with TestClient(create_app(Settings(weights=DEFAULT_WEIGHTS))) as c:
        yield c


@pytest.fixture(scope="module")
def est(shipped, h) -> dict:
    r = shipped.post("/v1/estimate", files={"image": ("sunny.jpg", PHOTO.read_bytes(), "image/jpeg")},
                     data={"pixels": str(PIXELS), "outputs": "global,local,panoramas,sky_dome,sh"})
    assert r.status_code == 200, r.text
    return h.strict_json(r)


def render(shipped, h, g: dict, codes: list, **kw) -> dict:
    body = {"sky_code": g["sky_code"], "sun_code": g["sun_code"], "sun_irradiance": g["sun_irradiance"],
            "sun": {"azimuth_deg": g["sun"]["azimuth_deg"], "elevation_deg": g["sun"]["elevation_deg"]},
            "local_codes": codes, "outputs": ["sky_dome", "panoramas", "sun_light"]}
    body.update(kw)
    r = shipped.post("/v1/render", json=body)
    assert r.status_code == 200, r.text
    return h.strict_json(r)


def test_the_photo_has_a_sun_and_every_verdict(est):
    g = est["global"]
    assert g["sun"] is not None and g["sun_irradiance"] > 0
    assert {p["visibility_class"] for p in est["pixels"]} == {"lit", "shadowed", "uncertain"}


def test_sun_light_and_the_dome_carry_the_reported_sun(shipped, est, h, tmp_path):
    """sun_light's irradiance has the reference as its RGB mean (1 %); the dome's sun has that energy (1 %) and its
    centroid within 1 degree of the reported direction; a dome rendered with sun: null is P0."""
    g = est["global"]
    E = g["sun_irradiance"]
    assert float(np.mean(est["sun_light"]["irradiance_rgb"])) == pytest.approx(E, rel=1e-2)
    dome = h.read_exr(g["sky_dome_exr"], tmp_path)[0]
    dome0 = h.read_exr(render(shipped, h, g, [], sun=None)["sky_dome_exr"], tmp_path)[0]
    assert sun_energy(dome, dome0) == pytest.approx(E, rel=1e-2)
    assert centroid_error_deg(dome, dome0, g["sun"]["direction"]) < 1.0


def test_each_point_carries_w_times_the_sun(shipped, est, h, tmp_path):
    """lit: 1 +- 0.01 of the reference; shadowed: <= 0.001; uncertain: its P(lit) (sun_visibility), 1 %; the centroid
    within 1 degree of the reported direction wherever there is sun; the SH are those of the composed panorama."""
    from model.lighting.sh import project_sh
    import torch

    g = est["global"]
    E = g["sun_irradiance"]
    px = est["pixels"]
    base = render(shipped, h, g, [p["local_code"] for p in px], sun_weight=[0.0] * len(px))
    for i, p in enumerate(px):
        P = h.read_exr(p["panorama_exr"], tmp_path)[0]
        P0 = h.read_exr(base["panoramas_exr"][i], tmp_path)[0]
        ratio = sun_energy(P, P0) / E
        verdict = p["visibility_class"]
        if verdict == "lit":
            assert ratio == pytest.approx(1.0, abs=0.01), (i, ratio)
        elif verdict == "shadowed":
            assert abs(ratio) <= 1e-3, (i, ratio)
        else:
            assert ratio == pytest.approx(p["sun_visibility"], rel=1e-2, abs=1e-3), (i, ratio)
        if ratio > 0.05:
            assert centroid_error_deg(P, P0, g["sun"]["direction"]) < 1.0, i
        L = project_sh(torch.from_numpy(P.transpose(2, 0, 1).astype(np.float64))[None])[0]
        np.testing.assert_allclose(np.asarray(p["sh"]["coefficients"]), L.numpy(), rtol=1e-4, atol=1e-4)


def test_a_moved_sun_marked_visible_is_carried_whole(shipped, est, h, tmp_path):
    """The issue's case: the sun moved to azimuth 60, elevation 25, sun_irradiance passed back, sun_visible true at
    two points: each panorama carries the full sun there (1 %), centroid within 1 degree."""
    g = est["global"]
    codes = [est["pixels"][i]["local_code"] for i in (1, 2)]  # a shadowed point's code too: the request decides
    sun = {"azimuth_deg": 60.0, "elevation_deg": 25.0}
    on = render(shipped, h, g, codes, sun=sun, sun_visible=[True, True])
    off = render(shipped, h, g, codes, sun=sun, sun_visible=[False, False])
    half = render(shipped, h, g, codes, sun=sun, sun_weight=[0.25, 1.0])
    E = g["sun_irradiance"]
    assert float(np.mean(on["sun_light"]["irradiance_rgb"])) == pytest.approx(E, rel=1e-2)
    for i in range(2):
        P, P0 = (h.read_exr(r["panoramas_exr"][i], tmp_path)[0] for r in (on, off))
        assert sun_energy(P, P0) / E == pytest.approx(1.0, abs=0.01)
        assert centroid_error_deg(P, P0, on["sun"]["direction"]) < 1.0
        Ph = h.read_exr(half["panoramas_exr"][i], tmp_path)[0]
        assert sun_energy(Ph, P0) / E == pytest.approx([0.25, 1.0][i], abs=0.01)


def test_no_sun_anywhere_with_sun_null(shipped, est, h, tmp_path):
    """sun: null: no sun_light, and neither the dome nor a point's panorama (even with sun_visible true) holds any sun
    energy at the estimate's sun direction: the 9x9 window's excess over its ring is < 1 % of the estimate's sun."""
    import torch

    from model.eval.metrics import sun_energy as window_energy

    g = est["global"]
    r = render(shipped, h, g, [est["pixels"][2]["local_code"]], sun=None, sun_visible=[True])
    assert r["sun_light"] is None and r["sun"] is None
    d = torch.tensor([g["sun"]["direction"]], dtype=torch.float32)
    for P in (h.read_exr(r["sky_dome_exr"], tmp_path)[0], h.read_exr(r["panoramas_exr"][0], tmp_path)[0]):
        e = window_energy(torch.from_numpy(P.transpose(2, 0, 1).copy())[None], d)
        assert float(e.mean()) < 0.01 * g["sun_irradiance"]
