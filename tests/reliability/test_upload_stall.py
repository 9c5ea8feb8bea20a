"""Hostile uploads cannot stall the server (issue 27): a real ``python -m service`` on 127.0.0.1 (its own process,
random tiny model), a /healthz probe polling it on a keep-alive connection while the uploads are in flight.

A 40,000,000x1 PNG (116 KB) used to be decoded and resized at full size on the event loop's GIL (6-10 s, +2 GB,
/healthz stalled 5-8 s). Now the header's aspect ratio is refused (422, over ``max_aspect_ratio`` = 32:1) before
any pixel is decoded, and an upload within the limits is decoded reduced to the size the network needs
(``model.imaging.decode_fitted``), in a worker thread inside the inference admission.
"""

from __future__ import annotations

import io
import threading
import time

import httpx
import numpy as np
import psutil
import pytest
from PIL import Image

from tests.reliability.servers import process_server

PROBE_EVERY_S = 0.02
HEALTHZ_MS = 100.0
"""The target of issue 27 for /healthz with hostile uploads in flight."""
STALL_MS = 500.0
"""No /healthz answer may take this long: a decode or inference holding the event loop shows as seconds."""


def assert_responsive(probe) -> None:
    """/healthz stayed on time: 95 % of the probes within :data:`HEALTHZ_MS` and none over :data:`STALL_MS`. (Over
    the ~60 probes of one test a 99th percentile is their maximum, which one scheduler hiccup of a shared 2-core
    machine sets; the bound on the maximum is what catches a blocked loop.)"""
    ms = np.asarray(probe.ms)
    assert len(ms) >= 50, len(ms)
    p95 = float(np.percentile(ms, 95))
    assert p95 < HEALTHZ_MS and ms.max() < STALL_MS, (p95, float(np.percentile(ms, 99)), float(ms.max()))


def png(w: int, h: int) -> bytes:
    """A w x h RGB PNG of one colour (compresses to almost nothing: 40,000,000x1 is 116 KB)."""
    buf = io.BytesIO()
    Image.new("RGB", (w, h), (90, 140, 200)).save(buf, "PNG")
    return buf.getvalue()


@pytest.fixture(scope="module")
def server():
    with process_server({"URBANLIGHT_QUEUE_SIZE": "8"}) as (url, pid):
        yield url, pid


class Probe:
    """Polls /healthz every PROBE_EVERY_S on one keep-alive connection in a thread; latencies in ms."""

    def __init__(self, url: str):
        self.url, self.ms, self.errors = url, [], []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=30) as http:
            while not self._stop.is_set():
                t0 = time.perf_counter()
                try:
                    r = http.get("/healthz")
                    if r.status_code != 200:
                        self.errors.append(r.status_code)
                    else:
                        self.ms.append((time.perf_counter() - t0) * 1e3)
                except httpx.HTTPError as e:
                    self.errors.append(repr(e))
                time.sleep(PROBE_EVERY_S)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(30)


def rounds(url: str, uploads: list[tuple[bytes, str]], seconds: float) -> list[httpx.Response]:
    """:func:`post_all` again and again for at least ``seconds`` (the probe gets a hundred samples or more)."""
    out: list[httpx.Response] = []
    t0 = time.perf_counter()
    while not out or time.perf_counter() - t0 < seconds:
        out += post_all(url, uploads)
    return out


def post_all(url: str, uploads: list[tuple[bytes, str]]) -> list[httpx.Response]:
    """The uploads sent at once, each on its own connection."""
    out: list = [None] * len(uploads)

    def one(i, data, fit):
        out[i] = httpx.post(url + "/v1/estimate", files={"image": ("x.png", data, "image/png")},
                            data={"fit": fit, "pixels": "[[0, 0]]"}, timeout=120)

    threads = [threading.Thread(target=one, args=(i, d, f)) for i, (d, f) in enumerate(uploads)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(180)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("size, fits", [((40_000_000, 1), ["resize", "pad", "crop"]),
                                        ((10_000_000, 4), ["resize", "pad"])], ids=["40000000x1", "10000000x4"])
def test_extreme_aspect_refused_while_healthz_answers(server, size, fits):
    url, pid = server
    data = png(*size)
    assert len(data) < 200_000
    rss0 = psutil.Process(pid).memory_info().rss
    with Probe(url) as probe:
        time.sleep(0.3)
        t0 = time.perf_counter()
        answers = post_all(url, [(data, f) for f in fits for _ in range(2)])
        took = time.perf_counter() - t0
        answers += rounds(url, [(data, f) for f in fits], 3.0)
    for r in answers:
        assert r.status_code == 422, r.text[:300]
        detail = r.json()["detail"]
        assert f"{size[0]}x{size[1]}" in detail and "aspect ratio" in detail and "32:1" in detail, detail
    assert took < 10.0, f"refusing {2 * len(fits)} uploads from their headers took {took:.1f} s"
    assert not probe.errors, probe.errors
    assert_responsive(probe)
    assert psutil.Process(pid).memory_info().rss - rss0 < 50 * 2**20


@pytest.mark.slow
def test_large_upload_within_limits_is_decoded_reduced(server):
    """32,000 x 1,000 (32 MP, at the 32:1 limit) with each fit: answered, /healthz on time, RSS bounded."""
    url, pid = server
    data = png(32_000, 1_000)
    proc = psutil.Process(pid)
    rss0 = proc.memory_info().rss
    peak = [rss0]
    stop = threading.Event()

    def sample():
        while not stop.is_set():
            peak.append(proc.memory_info().rss)
            time.sleep(0.05)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    with Probe(url) as probe:
        time.sleep(0.3)
        answers = rounds(url, [(data, f) for f in ("resize", "pad", "crop")], 1.0)
    stop.set()
    sampler.join(5)
    for r, fit in zip(answers, ("resize", "pad", "crop") * len(answers)):
        assert r.status_code == 200, r.text[:300]
        im = r.json()["image"]
        assert (im["width"], im["height"], im["fit"]["method"]) == (32_000, 1_000, fit)
    assert not probe.errors, probe.errors
    assert_responsive(probe)
    # one inference at a time: the decoded 32 MP RGB image (96 MB) plus reduced copies, not +2 GB
    assert max(peak) - rss0 < 300 * 2**20, (max(peak) - rss0) / 2**20
