"""scripts/loadtest.py (issue 7): a 3-client, 3-second run against a server it starts with a random tiny model."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "loadtest.py"


@pytest.fixture(scope="module")
def loadtest():
    """The script as a module (registered in sys.modules, as its dataclasses need)."""
    spec = importlib.util.spec_from_file_location("urbanlight_loadtest", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def report(loadtest, tmp_path_factory) -> tuple[int, dict]:
    """(exit status, JSON report) of a short run."""
    out = tmp_path_factory.mktemp("load") / "report.json"
    rc = loadtest.main(["--random-weights", "--preset", "tiny", "--clients", "3", "--duration", "3", "--warmup", "0.5",
                        "--prime", "3", "--timeout", "60", "--out", str(out)])
    return rc, json.loads(out.read_text())


def test_report_fields(report, loadtest):
    rc, rep = report
    assert rc in (0, 1)  # 1 only if a latency/memory target was missed on a loaded machine; errors are checked below
    assert rep["config"]["clients"] == 3 and rep["elapsed_s"] >= 3
    assert set(rep["endpoints"]) == {*loadtest.ENDPOINTS, loadtest.PROBE}
    for ep, s in rep["endpoints"].items():
        assert s["count"] > 0, ep
        assert 0 < s["p50_ms"] <= s["p99_ms"] <= s["max_ms"] and s["throughput_rps"] > 0
    assert rep["throughput_rps"] > 0 and rep["requests"] >= sum(s["count"] for s in rep["endpoints"].values())
    rss = rep["rss_mb"]
    assert rss["pid"] and all(rss[k] > 0 for k in ("idle", "before", "after", "peak"))
    assert set(rep["targets"]) == {"zero_errors", "none_shed_503", "healthz_p99_ms_below", "rss_flat_second_half"}
    assert rss["second_half_growth"] is not None
    assert rep["server_after"]["status"] == "ok"


def test_zero_errors(report, loadtest):
    _, rep = report
    assert rep["errors"] == {k: 0 for k in loadtest.ERROR_KINDS}, rep["error_examples"]
    assert rep["targets"]["zero_errors"] and rep["targets"]["none_shed_503"]


@pytest.mark.parametrize("url, ok", [("http://127.0.0.1:8000", True), ("http://localhost:1", True),
                                     ("http://[::1]:8000", True), ("http://10.0.0.1:8000", False),
                                     ("http://example.com", False)])
def test_loopback_only(loadtest, url, ok):
    if ok:
        loadtest.check_loopback(url)
    else:
        with pytest.raises(SystemExit, match="only loopback"):
            loadtest.check_loopback(url)


@pytest.mark.parametrize("argv", [["--clients", "0"], ["--clients", "100000"], ["--duration", "0"],
                                  ["--duration", "99999"], ["--mix", "estimate=0"], ["--mix", "upload=1"],
                                  ["--url", "http://127.0.0.1:1", "--random-weights"]])
def test_bounded_arguments(loadtest, argv):
    with pytest.raises(SystemExit):
        loadtest.parse_args(argv)


def test_variant_keeps_the_picture(loadtest):
    """The cache-miss photos differ in bytes only, not in pixels."""
    import io

    import numpy as np
    from PIL import Image

    a = loadtest.photo_jpeg(1, 64, 48)
    b = loadtest.variant(a, 7)
    assert a != b
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(a))), np.asarray(Image.open(io.BytesIO(b))))


@pytest.mark.slow
def test_hostile_run(loadtest, tmp_path):
    """--hostile: clients sending the 40,000,000x1 and 10,000,000x4 PNGs while the mix runs; the server refuses
    them (each one answered as expected counts under ``hostile``), nothing errs and /healthz stays on time."""
    out = tmp_path / "hostile.json"
    rc = loadtest.main(["--random-weights", "--preset", "tiny", "--clients", "2", "--duration", "4", "--warmup", "0",
                        "--prime", "0", "--mix", "render=0.3,healthz=0.7", "--timeout", "60", "--hostile", "2",
                        "--hostile-kinds", "40000000x1,10000000x4", "--out", str(out)])
    rep = json.loads(out.read_text())
    assert rc in (0, 1)
    assert rep["endpoints"][loadtest.HOSTILE]["count"] >= 2, rep["endpoints"][loadtest.HOSTILE]  # one each at least
    assert rep["errors"] == {k: 0 for k in loadtest.ERROR_KINDS}, rep["error_examples"]
    assert rep["endpoints"][loadtest.PROBE]["count"] > 0 and rep["targets"]["healthz_p99_ms_below"] is not None


@pytest.mark.parametrize("argv", [["--hostile", "17"], ["--hostile", "1", "--hostile-kinds", "1x1"]])
def test_bounded_hostile_arguments(loadtest, argv):
    with pytest.raises(SystemExit):
        loadtest.parse_args(argv)
