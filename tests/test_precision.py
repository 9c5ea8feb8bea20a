"""The precision policy (model.runtime) and what must not depend on it.

- SPEC-exact quantities (unit sun direction, sun probabilities summing to 1, elevation / azimuth of that direction,
  the dome sun's energy equal to the reported irradiance, visibility in [0, 1]) are exact with bf16 forced on the
  ``tiny`` preset, on every CPU; each check is shown to fail on the same quantity computed under autocast.
- bf16 outputs stay within tolerances derived from the measured drift (BF16_TOL), and every tensor a runner
  returns is float32.
- ``auto`` resolves through model.runtime.MEASURED: bf16 only for a (CPU class, mode) recorded as faster with a
  drift within DRIFT_LIMIT; tests run pinned to fp32 (tests/conftest.py).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from model import runtime
from model.facade import LightingModel
from model.lighting.frame import elaz_to_dir
from model.lighting.panorama import DOME_H, solid_angle
from model.lighting.sun import mean_sun_direction
from model.modes import MODES
from model.runtime import DRIFT_LIMIT, MEASURED, PRECISION_ENV, choose_precision, exact

EPS = torch.finfo(torch.float32).eps
XY = torch.tensor([[100.0, 120.0], [10.0, 200.0], [300.0, 20.0]])

BF16_TOL = {"z_local": 0.04, "sun_visibility": 0.012, "F_global_rel": 0.05, "sun_deg": 0.1, "T_mean": 0.15,
            "T_p99": 1.0}
"""bf16 against fp32 on the random ``tiny`` model (seed 1234, the session photo, 3 pixels), about 2.5x the largest
difference measured over the three modes on the 2-core AMD EPYC (Zen 4, avx512_bf16): max |dz_local| 0.0140,
max |d sun_visibility| 0.0038, max |dF_global| / max |F_global| 0.0169, sun direction 0.028 deg, and in the
panoramas' log space T = tonemap(H) (T_max 4.5) mean |dT| 0.058, 99th percentile 0.415 (random decoders amplify
rounding: a bf16 output of T ~ 4 is 1/64 coarse; the shipped weights drift 0.1-0.35 % in local RMSE on held-out
data, README). bf16 on AMX rounds the same inputs (issue 23 saw 0.0062 on z_local)."""


def bf16_runner(model, name: str) -> LightingModel:
    return model.with_mode(dataclasses.replace(MODES[name], precision="bf16"))


@pytest.fixture(scope="module")
def irr_model():
    """A random ``tiny`` model with the sun-irradiance head (the shipped weights' architecture has one)."""
    return LightingModel.build("tiny", seed=5, estimator={"sun_irradiance_head": True})


@pytest.fixture(scope="module", params=list(MODES))
def bf16_out(request, tiny_model, tiny_image):
    """Each mode's estimate of the session's first photo with 3 pixels, bf16 forced and in fp32 (same model)."""
    name = request.param
    r16 = bf16_runner(tiny_model, name)
    r32 = tiny_model.with_mode(dataclasses.replace(MODES[name], precision="fp32"))
    return name, r16, r16.estimate(tiny_image[:1], XY), r32.estimate(tiny_image[:1], XY)


# ---------------------------------------------------------------- SPEC-exact quantities under forced bf16

def assert_unit(d: torch.Tensor) -> None:
    assert d.dtype == torch.float32
    err = (torch.linalg.vector_norm(d.double(), dim=-1) - 1.0).abs().max().item()
    assert err <= 2 * EPS, f"sun direction norm off 1 by {err:.3g}"


def assert_sums_to_one(p: torch.Tensor) -> None:
    assert p.dtype == torch.float32 and bool((p >= 0).all())
    err = (p.double().sum(-1) - 1.0).abs().max().item()
    assert err <= 8 * EPS, f"probabilities sum to 1 +- {err:.3g}"


def sun_energy(P_sun: torch.Tensor) -> torch.Tensor:
    """Mean-RGB sum of H * Omega over the dome's sun layer (SPEC §2.3: it equals the reported irradiance), float64."""
    om = solid_angle(DOME_H, dtype=torch.float64)
    return (P_sun.double() * om).sum(dim=(-2, -1)).mean(-1)


def assert_energy(P_sun, irradiance) -> None:
    assert P_sun.dtype == torch.float32
    rel = ((sun_energy(P_sun) - irradiance.double()) / irradiance.double()).abs().max().item()
    assert rel <= 1e-5, f"sun energy off the irradiance by {rel:.3g} (relative)"


def test_sun_direction_is_unit_in_bf16(bf16_out):
    name, r, out, _ = bf16_out
    assert r.precision == "bf16"
    assert_unit(out["global"].sun_dir)


def test_unit_check_fails_under_autocast(tiny_model, tiny_image):
    """The same distribution through mean_sun_direction's body under autocast (what the service did): not unit."""
    r = bf16_runner(tiny_model, "balanced")
    g = r.global_lighting(r.encode(tiny_image))
    p = torch.softmax(torch.randn(8, 257, generator=torch.Generator().manual_seed(3)) * 3, 1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        exact_d = mean_sun_direction(torch.cat([g.sun_probs, p]))
        raw_d = mean_sun_direction.__wrapped__(torch.cat([g.sun_probs, p]))
    assert_unit(exact_d)
    with pytest.raises(AssertionError, match="norm off 1"):
        assert_unit(raw_d.float())


def test_sun_probabilities_sum_to_one_in_bf16(bf16_out):
    _, _, out, _ = bf16_out
    assert_sums_to_one(out["global"].sun_probs)
    assert 0.0 <= float(out["global"].no_sun_prob.min()) and float(out["global"].no_sun_prob.max()) <= 1.0


def test_probability_check_fails_under_autocast(tiny_model, tiny_image):
    """The sun head's logits, softmaxed in bf16 as autocast leaves them: the sum is off by more than rounding."""
    r = bf16_runner(tiny_model, "balanced")
    f = r.encode(tiny_image)
    with r._ctx():
        logits = tiny_model.estimator.global_codes(f.F_global)[2]
        assert logits.dtype == torch.bfloat16  # what the networks return under autocast
        p_raw = torch.softmax(logits, dim=1)
    with pytest.raises(AssertionError, match="sum to 1"):
        assert_sums_to_one(p_raw.float())
    assert_sums_to_one(r.global_lighting(f).sun_probs)


def test_sun_angles_match_the_direction_in_bf16(bf16_out):
    _, _, out, _ = bf16_out
    g = out["global"]
    torch.testing.assert_close(elaz_to_dir(g.sun_el, g.sun_az).float(), g.sun_dir, rtol=0, atol=4 * EPS)


SUNS = torch.nn.functional.normalize(torch.tensor([[0.3, 0.5, 0.8], [-0.6, 0.2, 0.4]]), dim=1)


@pytest.mark.parametrize("given", [False, True], ids=["predicted", "user_irradiance"])
def test_dome_sun_energy_is_the_irradiance_in_bf16(irr_model, tiny_image, given):
    r = bf16_runner(irr_model, "balanced")
    g = r.global_lighting(r.encode(tiny_image))
    irr = torch.tensor([3.5, 40.0]) if given else g.sun_irradiance
    assert irr is not None and bool((irr > 0).all())
    for sun in (SUNS, g.sun_dir):
        dome = r.decode_dome(g.z_sky, g.z_sun, sun, torch.ones(2, dtype=torch.bool), irr)
        if bool((sun[:, 2] > 0).all()):
            assert_energy(dome.P_sun, irr)


def test_energy_check_fails_under_autocast(irr_model, tiny_image):
    """The same sun layer kept in the autocast dtype (bf16) misses the irradiance by more than 1e-5."""
    r = bf16_runner(irr_model, "balanced")
    g = r.global_lighting(r.encode(tiny_image))
    irr = torch.tensor([3.5, 40.0])
    dome = r.decode_dome(g.z_sky, g.z_sun, SUNS, torch.ones(2, dtype=torch.bool), irr)
    assert_energy(dome.P_sun, irr)
    with pytest.raises(AssertionError, match="sun energy off"):
        assert_energy(dome.P_sun.bfloat16().float(), irr)


def test_visibility_in_unit_interval_and_outputs_float32_in_bf16(bf16_out):
    _, _, out, _ = bf16_out
    loc = out["local"]
    assert float(loc.sun_visibility.min()) >= 0.0 and float(loc.sun_visibility.max()) <= 1.0
    for name, t in (("F_global", out["features"].F_global), ("z_local", loc.z_local), ("vis", loc.sun_visibility),
                    ("P_local", out["P_local"]), ("P_global", out["dome"].P_global),
                    ("z_sky", out["global"].z_sky), ("sun_probs", out["global"].sun_probs)):
        assert t.dtype == torch.float32, name
        assert bool(torch.isfinite(t).all()), name


def test_exact_decorator_turns_autocast_off_and_casts():
    def f(a, b):
        return a @ b, torch.is_autocast_enabled("cpu")

    a = torch.randn(3, 4)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        raw, on = f(a, a.T)
        out, on_exact = exact(f)(a.bfloat16(), a.T)
    assert raw.dtype == torch.bfloat16 and on  # the undecorated body under autocast
    assert out.dtype == torch.float32 and not on_exact and exact(f).exact


# ---------------------------------------------------------------- bf16 drift within the measured tolerances

def test_bf16_within_measured_drift(bf16_out):
    from model.lighting.tonemap import tonemap

    name, _, o16, o32 = bf16_out
    dz = (o16["local"].z_local - o32["local"].z_local).abs().max().item()
    dv = (o16["local"].sun_visibility - o32["local"].sun_visibility).abs().max().item()
    F16, F32 = o16["features"].F_global, o32["features"].F_global
    dF = ((F16 - F32).abs().max() / F32.abs().max()).item()
    cos = (o16["global"].sun_dir * o32["global"].sun_dir).sum(-1).clamp(-1.0, 1.0)
    ang = torch.rad2deg(torch.arccos(cos)).max().item()
    dT = (tonemap(o16["P_local"]) - tonemap(o32["P_local"])).abs().flatten()
    assert dz <= BF16_TOL["z_local"], (name, dz)
    assert dv <= BF16_TOL["sun_visibility"], (name, dv)
    assert dF <= BF16_TOL["F_global_rel"], (name, dF)
    assert ang <= BF16_TOL["sun_deg"], (name, ang)
    assert dT.mean().item() <= BF16_TOL["T_mean"], (name, dT.mean().item())
    assert torch.quantile(dT, 0.99).item() <= BF16_TOL["T_p99"], (name, torch.quantile(dT, 0.99).item())
    assert dz > 0 and dF > 0  # bf16 really ran (else the comparison proves nothing)


def test_balanced_close_to_best_in_bf16(tiny_model, tiny_image):
    """issue 23's AMX failure test_balanced_close_to_best, both modes in bf16: windows ~ the full map."""
    b, best = bf16_runner(tiny_model, "balanced"), bf16_runner(tiny_model, "best")
    fb, fm = b.encode(tiny_image), best.encode(tiny_image)
    lb, lm = b.local_lighting(fb, XY), best.local_lighting(fm, XY)
    assert fb.M_vis is None and fm.M_vis is not None
    torch.testing.assert_close(lb.sun_visibility, lm.sun_visibility, rtol=0, atol=0.02)
    torch.testing.assert_close(lb.z_local, lm.z_local)  # same hourglass, same precision: the same codes


def test_render_of_an_estimate_reproduces_its_panoramas_in_bf16(tiny_model, tiny_image):
    """issue 23's AMX failure in the client: the panoramas rendered again from an estimate's codes and sun (what
    /v1/render does) match the estimate's, both bf16, within the bf16 tolerance (random decoders: a sun pixel of
    T ~ 3.4 moves 4.5 % per bf16 step, so linear rtol 1e-3 holds only in fp32, where the client test pins it)."""
    from model.lighting.tonemap import tonemap

    r = bf16_runner(tiny_model, "balanced")
    out = r.estimate(tiny_image, XY)
    g, loc = out["global"], out["local"]
    for b in range(tiny_image.shape[0]):
        n = XY.shape[0]
        rep = lambda t: t[b:b + 1].expand(n, *t.shape[1:])  # noqa: E731
        P, _ = r.render_local(loc.z_local[b], rep(g.z_sky), rep(g.z_sun), rep(g.sun_dir), rep(g.has_sun),
                              loc.sun_weight[b])
        assert P.dtype == torch.float32
        dT = (tonemap(P) - tonemap(out["P_local"][b])).abs().flatten()
        assert dT.mean().item() <= BF16_TOL["T_mean"] and torch.quantile(dT, 0.99).item() <= BF16_TOL["T_p99"]


@pytest.mark.precision("auto")
def test_cpu_class_env_reproduces_another_class(monkeypatch, tiny_model):
    monkeypatch.setenv(runtime.CPU_CLASS_ENV, "amx")
    assert runtime.cpu_class() == "amx"
    assert tiny_model.with_mode("balanced").precision == MEASURED["amx"]["modes"]["balanced"]
    monkeypatch.setenv(runtime.CPU_CLASS_ENV, "z80")
    with pytest.raises(ValueError, match="URBANLIGHT_CPU_CLASS"):
        runtime.cpu_class()


def test_encode_features_float32_in_bf16(tiny_model, tiny_image):
    """issue 23's AMX failure `BFloat16 did not match Float`: the cached F_global is float32 in every precision."""
    r = bf16_runner(tiny_model, "balanced")
    got = r.encode(tiny_image).F_global
    with torch.no_grad():
        want = tiny_model.estimator.forward_features(tiny_image)
    assert got.dtype == want.dtype == torch.float32
    assert ((got - want).abs().max() / want.abs().max()).item() <= BF16_TOL["F_global_rel"]


# ---------------------------------------------------------------- the policy

def test_explicit_precision_is_kept_and_bad_values_refused(monkeypatch):
    monkeypatch.setenv(PRECISION_ENV, "bf16")
    assert choose_precision("fp32") == "fp32" and choose_precision("bf16", mode="fast") == "bf16"
    with pytest.raises(ValueError, match="precision"):
        choose_precision("fp16")
    monkeypatch.setenv(PRECISION_ENV, "int8")
    with pytest.raises(ValueError, match=PRECISION_ENV):
        choose_precision("auto", mode="best")


def test_tests_are_pinned_to_fp32():
    assert choose_precision("auto", mode="balanced") == "fp32" == choose_precision("auto")


@pytest.mark.precision("bf16")
def test_marker_forces_bf16(tiny_model):
    assert choose_precision("auto", mode="fast") == "bf16"
    assert tiny_model.with_mode("fast").identity["precision"] == "bf16"


@pytest.mark.precision("auto")
@pytest.mark.parametrize("cls", ["amx", "amd_avx512_bf16", "intel_avx512_bf16", "avx512", "avx2", "other"])
def test_auto_follows_the_measured_table(monkeypatch, tiny_model, cls):
    monkeypatch.setattr(runtime, "cpu_class", lambda: cls)
    for mode in MODES:
        want = MEASURED.get(cls, {}).get("modes", {}).get(mode, "fp32")
        assert choose_precision("auto", "cpu", mode) == want
        assert tiny_model.with_mode(mode).precision == want
        assert choose_precision("auto", "cpu", f"{mode}+compile") == want
    assert choose_precision("auto", "cpu") == "fp32"  # no mode (training without its probe, helpers): fp32
    assert runtime.policy()["modes"] == {m: MEASURED.get(cls, {}).get("modes", {}).get(m, "fp32") for m in MODES}


@pytest.mark.precision("auto")
def test_amx_simulated_by_has_amx(monkeypatch):
    """issue 23's reproduction switch: has_amx patched True is the AMX class (balanced and best bf16 there)."""
    monkeypatch.setattr(runtime, "has_amx", lambda: True)
    assert runtime.cpu_class() == "amx"
    assert [choose_precision("auto", "cpu", m) for m in MODES] == [MEASURED["amx"]["modes"][m] for m in MODES]


def test_every_bf16_choice_has_its_figures():
    """A (class, mode) may resolve to bf16 only with a recorded speed-up > 1 and a drift <= DRIFT_LIMIT."""
    assert MEASURED and all({"machine", "speed", "drift", "modes", "why"} <= set(e) for e in MEASURED.values())
    for cls, e in MEASURED.items():
        assert set(e["modes"]) == set(MODES), cls
        for mode, p in e["modes"].items():
            assert p in ("fp32", "bf16")
            if p == "bf16":
                assert (e["bf16_speedup"][mode] or 0) > 1.0, (cls, mode)
                assert e["drift_max"][mode] is not None and e["drift_max"][mode] <= DRIFT_LIMIT, (cls, mode)


def test_cuda_and_unknown_classes_are_fp32(monkeypatch):
    monkeypatch.delenv(PRECISION_ENV)
    assert runtime.policy("cuda")["modes"] == {m: "fp32" for m in MODES}
    monkeypatch.setattr(runtime, "cpu_class", lambda: "riscv")
    assert [choose_precision("auto", "cpu", m) for m in MODES] == ["fp32"] * 3


# ---------------------------------------------------------------- the service says what ran

@pytest.mark.precision("auto")
@pytest.mark.parametrize("cls", ["amx", "avx2", "bf16-balanced"])
def test_service_reports_the_precision_that_ran(monkeypatch, tmp_path, cls):
    """GET /v1/model (before and after a mode loads) and each estimate name the precision the mode ran in
    ("bf16-balanced": a class whose entry picks bf16 for balanced only, so both precisions are reported)."""
    from fastapi.testclient import TestClient

    from service.main import create_app
    from service.settings import Settings
    from tests.service.conftest import png_bytes

    if cls == "bf16-balanced":
        entry = {**MEASURED["amx"], "modes": {"fast": "fp32", "balanced": "bf16", "best": "fp32"}}
        monkeypatch.setitem(MEASURED, "amx", entry)
        cls = "amx"
    monkeypatch.setenv(runtime.CPU_CLASS_ENV, cls)
    path = tmp_path / "tiny.pt"
    LightingModel.build("tiny", seed=0).save(path, {"name": "urbanlight-tiny-test"})
    with TestClient(create_app(Settings(weights=path, max_pixels_per_request=4, max_concurrency=1))) as c:
        want = {m: MEASURED[cls]["modes"][m] for m in MODES}
        before = {m["name"]: m["precision"] for m in c.get("/v1/model").json()["modes"]}
        assert {m: before[m] for m in MODES} == want
        for mode in ("fast", "balanced"):
            r = c.post("/v1/estimate", files={"image": ("p.png", png_bytes(), "image/png")},
                       data={"pixels": "[[10, 20]]", "quality": mode, "outputs": "global,local"})
            assert r.status_code == 200, r.text
            j = r.json()
            assert j["model"]["precision"] == want[mode]
            if j["global"]["sun"] is not None:
                assert abs(float(np.linalg.norm(j["global"]["sun"]["direction"])) - 1.0) <= 1e-6
        after = {m["name"]: (m["precision"], m["loaded"]) for m in c.get("/v1/model").json()["modes"]}
        assert after["balanced"] == (want["balanced"], True) and after["fast"][0] == want["fast"]
