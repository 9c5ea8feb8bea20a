"""The bench's precision tables (--both-precisions) and its check of model.runtime's policy, on synthetic results
(the bench run itself is tests/bench/test_bench.py, slow)."""

from __future__ import annotations

from model.bench.report import format_table
from model.bench.run import build_parser, policy_check, precision_table
from model.runtime import DRIFT_LIMIT, MEASURED


def lat(p50: dict) -> dict:
    return {c: {"p50_ms": v, "p90_ms": v, "n": 3, "all_ms": [v] * 3, "gflop": None} for c, v in p50.items()}


def res(drift: dict | None = None) -> dict:
    ident = lambda p: {"identity": {"precision": p, "local_decoder": "renderer", "visibility": "pixels"}}  # noqa: E731
    return {
        "machine": {"cpu": "test", "cores": 2, "isa_class": "avx512", "precision_class": "amd_avx512_bf16",
                    "torch": "x", "threads": 1},
        "modes": {"fast": {}, "balanced": {}},
        "variants": {"fast/shipped": ident("fp32"), "fast@bf16/shipped": ident("bf16"),
                     "balanced/shipped": ident("fp32"), "balanced@bf16/shipped": ident("bf16")},
        "latency": {"fast/shipped": lat({"global": 100.0, "px4": 400.0}),
                    "fast@bf16/shipped": lat({"global": 80.0, "px4": 500.0}),  # slower with 4 pixels
                    "balanced/shipped": lat({"global": 200.0, "px4": 1000.0}),
                    "balanced@bf16/shipped": lat({"global": 150.0, "px4": 700.0})},
        "memory": {}, "accuracy": {}, "drift": drift or {}, "savings": {}, "output_drift": {},
    }


def test_precision_table_pairs_each_mode_with_its_twin():
    rows = {(r["mode"], r["case"]): r for r in precision_table(res())}
    assert set(rows) == {("fast", "global"), ("fast", "px4"), ("balanced", "global"), ("balanced", "px4")}
    assert rows[("balanced", "px4")]["bf16_speedup"] == 1000.0 / 700.0
    assert rows[("fast", "px4")]["fp32_p50_ms"] == 400.0 and rows[("fast", "px4")]["bf16_p50_ms"] == 500.0


def test_policy_check_needs_every_case_faster_and_small_drift():
    r = res({"fast": {"sun_E_ang_mean_deg": 0.001, "local_rmse_linear": 0.001},
             "balanced": {"sun_E_ang_mean_deg": 0.005, "local_rmse_linear": DRIFT_LIMIT + 0.001}})
    r["precision_table"] = precision_table(r)
    pc = policy_check(r)["modes"]
    assert pc["fast"]["implied"] == "fp32"  # one case slower
    assert pc["balanced"]["implied"] == "fp32" and pc["balanced"]["drift_from"] == "held-out drift"  # drift too big
    r["drift"]["balanced"]["local_rmse_linear"] = 0.01
    pc = policy_check(r)["modes"]
    assert pc["balanced"]["implied"] == "bf16"
    assert pc["balanced"]["policy"] == MEASURED["amd_avx512_bf16"]["modes"]["balanced"]
    assert pc["balanced"]["agrees"] == (pc["balanced"]["policy"] == "bf16")
    md = format_table({**r, "policy_check": policy_check(r)})
    assert "bf16 autocast against fp32, per mode" in md and "Precision policy check" in md and "| balanced | shipped |" in md


def test_policy_check_without_drift_stays_fp32():
    r = res()
    r["precision_table"] = precision_table(r)
    assert policy_check(r)["modes"]["balanced"] == {**policy_check(r)["modes"]["balanced"], "implied": "fp32",
                                                      "drift": None, "drift_from": "not measured"}


def test_cli_options():
    a = build_parser().parse_args(["--both-precisions", "--output-drift", "3"])
    assert a.both_precisions and a.output_drift == 3
    assert not build_parser().parse_args([]).both_precisions
