"""`python -m model.bench` in its quickest form on random `tiny` weights: every JSON field the README table and the
targets read is there and plausible."""

from __future__ import annotations

import json
import math

import pytest

from model.bench.run import main
from tests.train.fake_data import make_fake_dataset

pytestmark = pytest.mark.slow  # ~1 min: worker processes, every variant warmed up and timed


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    root = tmp_path_factory.mktemp("bench")
    data = make_fake_dataset(root / "data", scenes=2, lightings=1, probes=4)
    out = root / "out"
    rc = main(["--weights", "random:tiny", "--reference-preset", "tiny", "--data", str(data), "--quick",
               "--modes", "fast,best", "--cases", "global,px4", "--repeats", "2", "--limit", "2", "--drift-limit", "1",
               "--out", str(out),
               "--threads", "1"])
    assert rc == 0
    return json.loads((out / "bench.json").read_text()), out


def _pos(x) -> bool:
    return isinstance(x, (int, float)) and math.isfinite(x) and x > 0


def test_files(bench):
    res, out = bench
    md = (out / "bench.md").read_text()
    assert "Machine: " in md and "| reference/paper |" in md and "What each rule saves" in md
    assert (out / "bench.png").stat().st_size > 1000
    assert res["format"] == "urbanlight-bench" and res["wall_s"] > 0


def test_machine(bench):
    m = bench[0]["machine"]
    assert m["cpu"] and m["cores"] >= 1 and m["threads"] == 1 and m["torch"]
    assert m["isa_class"] in ("amx", "avx512", "avx2", "other") and isinstance(m["amx_bf16"], bool)
    f = m["others_cpu_fraction"]  # Linux: other processes' share of the CPU time during the run
    assert f is None or 0.0 <= f <= 1.0
    assert m["busy"] == (f > 0.10) if f is not None else isinstance(m["busy"], bool)


def test_others_cpu_fraction_subtracts_the_bench_itself(monkeypatch):
    from model.bench import run

    monkeypatch.setattr(run, "_cpu_busy_s", lambda: 110.0)
    monkeypatch.setattr(run, "_own_cpu_s", lambda: 54.0)
    # 10 CPU-s busy in all over 10 s on 2 cores, 4 of them the bench's own: others 6 / 20
    assert run.others_cpu_fraction(100.0, 50.0, 10.0, 2) == pytest.approx(0.3)
    assert run.others_cpu_fraction(100.0, 40.0, 10.0, 2) == 0.0  # never negative (children counted late)
    assert run.others_cpu_fraction(None, 50.0, 10.0, 2) is None
    monkeypatch.setattr(run, "_cpu_busy_s", lambda: None)
    assert run.others_cpu_fraction(100.0, 50.0, 10.0, 2) is None


def test_variants_and_latency(bench):
    res = bench[0]
    expected = {"reference/paper", "fast/paper", "best/paper", "reference/shipped", "fast/shipped", "best/shipped"}
    assert expected <= set(res["variants"]) and expected <= set(res["latency"])
    for n in expected:
        for c in ("global", "px4"):
            st = res["latency"][n][c]
            assert st["n"] == (1 if n.endswith("/paper") else 2), (n, c, st)
            assert _pos(st["p50_ms"]) and st["p90_ms"] >= st["p50_ms"] and _pos(st["gflop"])
            assert _pos(st["speedup_vs_reference_paper"]) and _pos(st["speedup_vs_reference_same_model"])
    assert res["latency"]["reference/paper"]["px4"]["speedup_vs_reference_paper"] == pytest.approx(1.0)
    # the reference computes every head and renders one by one: more FLOPs than best, and best than fast
    g = {n: res["latency"][n]["px4"]["gflop"] for n in ("reference/paper", "best/paper", "fast/paper")}
    assert g["reference/paper"] > g["best/paper"] > g["fast/paper"], g
    assert res["variants"]["fast/paper"]["identity"]["local_decoder"] == "sh_head"
    assert res["variants"]["fast/shipped"]["identity"]["note"]  # random weights: no add-on, says so
    for n in expected:
        assert _pos(res["memory"][n]["peak_rss_mb"])


def test_accuracy_drift_savings_targets(bench):
    res = bench[0]
    assert set(res["accuracy"]) == {"fast", "best"} and set(res["drift"]) == {"fast", "best"}
    for a in res["accuracy"].values():
        assert a["n_samples"] == 2 and a["precision"] in ("fp32", "bf16")
        for k in ("sun_E_ang_mean_deg", "no_sun_accuracy", "local_log_mae", "diffuse_relight_rmse"):
            assert isinstance(a[k], float) and math.isfinite(a[k]), (k, a)
    for d in res["drift"].values():  # on --drift-limit's samples, both precisions on the same ones
        assert d["local_rmse_linear"] is not None and d["local_rmse_linear"] >= 0 and d["n_samples"] == 1
    assert "fp32 (on the first 1)" in (bench[1] / "bench.md").read_text()
    rules = [s["saving"] for s in res["savings"]["shipped"]]
    assert len(rules) >= 10 and any("no-sun" in r for r in rules) and any("one batch" in r for r in rules)
    for s in res["savings"]["shipped"]:
        assert s["speedup"] is None or _pos(s["speedup"])
    t = res["targets"]
    assert {"best_path_paper_speedup_1img_4px", "fastest_mode_global_ms", "paper_width_peak_rss_mb",
            "bf16_drift_max"} <= set(t)


def test_a_far_slower_variant_is_timed_once(monkeypatch):
    import time

    from model.bench import worker

    monkeypatch.setattr(worker, "SLOW_S", 0.01)
    calls = {"fast": 0, "slow": 0}

    def fast():
        calls["fast"] += 1

    def slow():
        calls["slow"] += 1
        time.sleep(0.05)

    t = worker._interleaved({"fast": fast, "slow": slow}, repeats=5)
    assert calls == {"fast": 6, "slow": 2}  # a warm-up call each, then 5 timings and 1
    assert t["slow"] >= 50 > t["fast"]
    calls.update(fast=0, slow=0)
    monkeypatch.setattr(worker, "SLOW_S", 10.0)  # not slow enough in absolute terms: timed like the others
    worker._interleaved({"fast": fast, "slow": slow}, repeats=3)
    assert calls == {"fast": 4, "slow": 4}


def test_bf16_rows_of_the_wide_model_skipped_only_when_hopeless():
    from model.bench.run import _bf16_hopeless

    def row(speedup):
        return {"saving": "bf16 autocast on this CPU (renderer, 4 pixels)", "without": "fp32", "with": "bf16",
                "speedup": speedup}

    assert "58x slower" in _bf16_hopeless([row(1 / 58)]) and "renderer, 4 pixels" in _bf16_hopeless([row(1 / 58)])
    assert _bf16_hopeless([{**row(1 / 58), "with": "channels_last"}]) is None  # only fp32-vs-bf16 rows count
    assert _bf16_hopeless([row(0.7)]) is None and _bf16_hopeless([row(None)]) is None
    assert _bf16_hopeless(None) is None and _bf16_hopeless([]) is None
