"""Shared fixtures: a random `tiny` LightingModel and its saved checkpoint (session-scoped), hypothesis profile,
and the tests' precision pin.

Precision: every test runs with ``auto`` resolved to fp32 (``URBANLIGHT_PRECISION=fp32``, set before any fixture
or subprocess is made), so numbers compare the same on every CPU class; a test of bf16 forces it
(``precision="bf16"``), and a test of the policy itself is marked ``@pytest.mark.precision("auto")`` (the machine's
own choice) or ``@pytest.mark.precision("bf16")`` (``auto`` = bf16, as on an AMX machine). ``URBANLIGHT_TEST_PRECISION
=bf16`` pins the whole run to bf16 instead (to see which comparisons a bf16 machine would fail without the pin).

The networks are imported inside the fixtures, so test modules that need no network (geometry, imaging, files)
collect and run even while ``model.nets`` is incomplete.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, settings

# Shared CPUs: wall-clock deadlines make property tests flaky, so none; a fixed example budget keeps them fast.
settings.register_profile("urbanlight", deadline=None, max_examples=60,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("thorough", deadline=None, max_examples=1000)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "urbanlight"))

PRECISION_ENV = "URBANLIGHT_PRECISION"  # model.runtime.PRECISION_ENV (not imported: no torch-heavy import here)
PINNED_PRECISION = os.environ.get("URBANLIGHT_TEST_PRECISION", "fp32")
os.environ[PRECISION_ENV] = PINNED_PRECISION  # before any session fixture builds a runner or a server


@pytest.fixture(autouse=True)
def _pinned_precision(request, monkeypatch):
    """``auto`` = PINNED_PRECISION for the test; ``@pytest.mark.precision("auto" | "fp32" | "bf16")`` changes it
    for one test ("auto": the machine's own policy)."""
    m = request.node.get_closest_marker("precision")
    want = m.args[0] if m else PINNED_PRECISION
    if want == "auto":
        monkeypatch.delenv(PRECISION_ENV, raising=False)
    else:
        monkeypatch.setenv(PRECISION_ENV, want)
    yield


CPU_LOG = os.environ.get("URBANLIGHT_TEST_CPU_LOG")
"""If set, a file to which each test's wall and CPU seconds (this process and its waited-for children, setup and
teardown included) are appended as JSON lines: on a shared machine CPU seconds estimate what a test costs on an idle
one, where wall time does not."""


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    if not CPU_LOG:
        yield
        return
    import json
    import resource
    import time

    def cpu() -> float:
        s, c = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime

    w0, c0 = time.perf_counter(), cpu()
    yield
    with open(CPU_LOG, "a") as f:
        f.write(json.dumps({"test": item.nodeid, "wall_s": round(time.perf_counter() - w0, 3),
                            "cpu_s": round(cpu() - c0, 3)}) + "\n")


SLOW_LIST = Path(__file__).with_name("slow_tests.txt")
"""Tests marked ``slow`` by measurement (tests/select_slow.py: the heaviest, by CPU seconds, until the rest of
``-m "not slow"`` fits its budget), besides those marked in their own files."""


def _measured_slow() -> set[str]:
    if not SLOW_LIST.is_file():
        return set()
    return {line.split(None, 1)[1].strip() for line in SLOW_LIST.read_text().splitlines()
            if line.strip() and not line.startswith("#")}


def pytest_collection_modifyitems(config, items):
    slow = _measured_slow()
    files = tuple(t for t in slow if "::" not in t)
    for item in items:
        if item.nodeid in slow or item.nodeid.startswith(files):
            item.add_marker(pytest.mark.slow)


TINY_SEED = 1234
"""Seed of the session's random `tiny` model."""


@pytest.fixture(scope="session")
def tiny_model():
    """A `tiny` LightingModel with random weights (seed TINY_SEED). Shared: do not modify it."""
    from model.facade import LightingModel

    return LightingModel.build("tiny", seed=TINY_SEED)


@pytest.fixture(scope="session")
def tiny_checkpoint(tiny_model, tmp_path_factory):
    """Path of the session model saved as a SPEC §6 checkpoint."""
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    tiny_model.save(path, meta={"name": "urbanlight-tiny-test", "data_seeds": [0, 10], "steps": 0})
    return path


@pytest.fixture(scope="session")
def tiny_image():
    """A fixed (2, 3, 240, 320) random photo in [0, 1], with saturated (exactly 1) and black (exactly 0) patches."""
    g = torch.Generator().manual_seed(7)
    x = torch.rand(2, 3, 240, 320, generator=g)
    x[:, :, 10:20, 10:30] = 1.0
    x[:, :, 200:210, 250:270] = 0.0
    return x


@pytest.fixture()
def home(tmp_path, monkeypatch):
    """$URBANLIGHT_HOME in a fresh temporary directory (runs, caches, eval output go there)."""
    monkeypatch.setenv("URBANLIGHT_HOME", str(tmp_path / "home"))
    return tmp_path / "home"
